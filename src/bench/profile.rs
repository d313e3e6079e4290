//! `trackvla profile`: median per-stage times of one full-window tracking
//! step (and one VQA token) on any model, device and dtype, with device
//! synchronisation at every stage boundary so that the times are device times.
//!
//! The step is the serving one: a new 640×480 JPEG decoded and preprocessed,
//! its frame through the vision tower, then `batch` tracking requests of a
//! full history window (`history_frames` coarse frames + the fine current
//! frame, as sessions hold them) through the projector, one left-padded LLM
//! prefill and the action head; then one greedy VQA token after a
//! tracking-length prefix (KV cache). Per-layer figures at full width come
//! from `--vision-layers 1 --llm-layers 1` on the `trackvla-7b` preset
//! (docs/PERFORMANCE.md).

use std::time::Instant;

use candle_core::Tensor;
use serde::{Deserialize, Serialize};

use crate::device::DtypeArg;
use crate::error::{Error, Result};
use crate::model::llama::KvCache;
use crate::model::loader::{load_model, LoadOptions, Quantize};
use crate::model::preprocess::{decode_image, ImageLimits};
use crate::model::{HistoryFrame, Noise, TrackRequest, TrackVla};

/// Flags of `trackvla profile`.
#[derive(clap::Args, Debug, Clone)]
pub struct ProfileArgs {
    /// Checkpoint folder, or a preset name (`tiny`, `trackvla-7b`) for seeded
    /// random weights.
    #[arg(long, default_value = "tiny")]
    pub model: String,
    /// Use only the first N vision blocks (e.g. 1: the per-layer cost).
    #[arg(long)]
    pub vision_layers: Option<usize>,
    /// Use only the first N LLM layers.
    #[arg(long)]
    pub llm_layers: Option<usize>,
    /// Compute dtype (auto: bf16 on CUDA and, for full-width models, on a CPU
    /// with AVX-512 BF16; else f32).
    #[arg(long, value_enum, default_value = "auto")]
    pub dtype: DtypeArg,
    /// Quantize the LLM's linear layers at load (q8_0 | q4k).
    #[arg(long, value_enum)]
    pub quantize: Option<Quantize>,
    /// auto, cpu, cuda or cuda:N.
    #[arg(long, default_value = "auto")]
    pub device: String,
    /// Timed repetitions of every stage (after one untimed warm-up run).
    #[arg(long, default_value_t = 5)]
    pub repeat: usize,
    /// Tracking requests (sessions) run as one batch through the LLM and head;
    /// the vision stage encodes this many new frames in one call. A list
    /// (`1,8`) profiles each size on the model loaded once (one report each).
    #[arg(long = "batch", value_delimiter = ',', default_value = "1")]
    pub batches: Vec<usize>,
    /// Seed of a preset's random weights.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Print the report as one JSON line (else a table).
    #[arg(long)]
    pub json: bool,
}

/// Median stage times of [`profile`], milliseconds, plus what was measured.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct ProfileReport {
    pub model: String,
    pub device: String,
    pub dtype: String,
    pub quantize: Option<Quantize>,
    pub vision_layers: usize,
    pub llm_layers: usize,
    pub batch: usize,
    pub repeat: usize,
    /// Tokens of one request's tracking prompt (full history window).
    pub prompt_tokens: usize,
    /// Model load (or random initialisation), seconds.
    pub load_s: f64,
    /// Decode + preprocess of one 640×480 JPEG, and its copy to the device.
    pub decode_ms: f64,
    /// Vision tower + pooling, per frame (the `batch` new frames in one call).
    pub vision_per_frame_ms: f64,
    /// Projector + text embeddings of the batch's prompts (input embeddings).
    pub projector_ms: f64,
    /// One left-padded LLM prefill over the batch's prompts.
    pub llm_prefill_ms: f64,
    /// Action head (all DDIM steps) and best-anchor choice for the batch.
    pub head_ms: f64,
    /// The whole step: decode of one frame, vision of `batch` frames,
    /// projector, prefill and head (what a batch of robots waits for).
    pub track_step_ms: f64,
    /// One greedy token after a tracking-length prefix (KV cache), batch 1.
    pub vqa_token_ms: f64,
    /// Peak resident set of the process (VmHWM), MiB.
    pub peak_rss_mib: f64,
    /// GPU memory in use (total − free, the driver's count: this process's
    /// context and pool included, and any other process's), the largest of
    /// the readings after each stage, MiB; `None` on the CPU.
    pub gpu_used_mib: Option<f64>,
    /// `RAYON_NUM_THREADS` when set (CPU runs).
    pub threads: Option<usize>,
    /// The packed CPU kernel of the linear layers (bf16 on a CPU that has
    /// one, [`crate::model::packed`]); `None` when candle runs them.
    #[serde(default)]
    pub cpu_kernel: Option<String>,
}

/// A 640×480 camera-like JPEG (q80), the size a robot sends.
pub fn camera_jpeg() -> Result<Vec<u8>> {
    let img = image::RgbImage::from_fn(640, 480, |x, y| {
        image::Rgb([(x % 256) as u8, (y % 256) as u8, ((x * y) % 251) as u8])
    });
    let mut out = Vec::new();
    let enc = image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 80);
    img.write_with_encoder(enc)
        .map_err(|e| Error::Image(e.to_string()))?;
    Ok(out)
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    match v.len() {
        0 => 0.0,
        n if n % 2 == 1 => v[n / 2],
        n => 0.5 * (v[n / 2 - 1] + v[n / 2]),
    }
}

/// Runs `f` once untimed (warm-up: kernel loading, cuBLAS handles, caches),
/// then `repeat` times, each ended by a device synchronisation; the median ms.
fn timed<T>(m: &TrackVla, repeat: usize, mut f: impl FnMut() -> Result<T>) -> Result<f64> {
    f()?;
    crate::device::synchronize(m.device())?;
    let mut v = Vec::with_capacity(repeat);
    for _ in 0..repeat {
        let t = Instant::now();
        let out = f()?;
        crate::device::synchronize(m.device())?;
        v.push(crate::elapsed_ms(t));
        // The outputs are still alive here: the reading includes them.
        GPU_USED_MAX.with(|g| {
            if let Some(u) = gpu_used_mib(m.device()) {
                g.set(g.get().max(u));
            }
        });
        drop(out);
    }
    Ok(median(v))
}

thread_local! {
    /// The largest [`gpu_used_mib`] reading of this thread's [`timed`] runs.
    static GPU_USED_MAX: std::cell::Cell<f64> = const { std::cell::Cell::new(0.0) };
}

/// Peak resident set (VmHWM) of this process in MiB; 0 where unknown.
pub fn peak_rss_mib() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmHWM:"))
                .and_then(|l| l.split_whitespace().nth(1))
                .and_then(|k| k.parse::<f64>().ok())
        })
        .map_or(0.0, |kib| kib / 1024.0)
}

/// GPU memory in use on `device` (total − free), MiB; `None` off CUDA.
pub fn gpu_used_mib(device: &candle_core::Device) -> Option<f64> {
    #[cfg(feature = "cuda")]
    if let candle_core::Device::Cuda(d) = device {
        let (free, total) = d.cuda_stream().context().mem_get_info().ok()?;
        return Some(total.saturating_sub(free) as f64 / (1u64 << 20) as f64);
    }
    let _ = device;
    None
}

/// Loads the model of `args` once and measures every stage for each batch
/// size (see the module doc), one report per size.
pub fn profile(args: &ProfileArgs) -> Result<Vec<ProfileReport>> {
    if args.repeat == 0 || args.batches.is_empty() || args.batches.contains(&0) {
        return Err(Error::Invalid(
            "--repeat and every --batch size must be at least 1".into(),
        ));
    }
    let device = crate::device::parse_device(&args.device)?;
    let opts = LoadOptions {
        dtype: args
            .dtype
            .resolve(&device, crate::model::loader::llm_width(&args.model)),
        device,
        seed: args.seed,
        quantize: args.quantize,
        vision_layers: args.vision_layers,
        llm_layers: args.llm_layers,
        ..Default::default()
    };
    let t = Instant::now();
    let mut m = load_model(&args.model, &opts)?;
    crate::device::synchronize(m.device())?;
    let load_s = t.elapsed().as_secs_f64();
    m.set_synced_timing(true);
    args.batches
        .iter()
        .map(|&batch| profile_batch(&m, args, batch, load_s))
        .collect()
}

/// The stages of one batch size on a loaded model.
fn profile_batch(
    m: &TrackVla,
    args: &ProfileArgs,
    batch: usize,
    load_s: f64,
) -> Result<ProfileReport> {
    let repeat = args.repeat;
    GPU_USED_MAX.with(|g| g.set(0.0));

    let jpeg = camera_jpeg()?;
    let decode_ms = timed(m, repeat, || {
        let img = decode_image(&jpeg, ImageLimits::default())?;
        m.preprocess(std::slice::from_ref(&img))
    })?;
    let img = decode_image(&jpeg, ImageLimits::default())?;
    let images = vec![img; batch];
    let px = m.preprocess(&images)?;
    let vision_ms = timed(m, repeat, || m.encode_pixels(px.clone()))?;
    let frames = m.encode_pixels(px.clone())?.frames()?;
    let current = frames
        .first()
        .ok_or_else(|| Error::Invalid("no frame".into()))?
        .clone();
    let history = (0..m.config.history_frames)
        .map(|_| HistoryFrame::from_tokens(&current))
        .collect::<Result<Vec<_>>>()?;
    let instruction = "Follow the man in the black suit";
    let prompt = m.prompts().track(history.len(), instruction)?;
    let coarse: Vec<&Tensor> = history.iter().map(|h| h.coarse()).collect();

    let projector_ms = timed(m, repeat, || {
        (0..batch)
            .map(|_| m.input_embeds(&prompt, &coarse, Some(&current.fine)))
            .collect::<Result<Vec<_>>>()
    })?;
    let embeds = (0..batch)
        .map(|_| m.input_embeds(&prompt, &coarse, Some(&current.fine)))
        .collect::<Result<Vec<_>>>()?;
    let llm_prefill_ms = timed(m, repeat, || m.llm().forward_sequences(&embeds))?;
    let head_ms = match m.action_head() {
        Some(head) => {
            let cond = Tensor::zeros((batch, m.config.llm.hidden_size), m.dtype(), m.device())?;
            let noise = (0..batch)
                .map(|b| m.noise(&Noise::Seed(b as u64)))
                .collect::<Result<Vec<_>>>()?;
            let noise = Tensor::stack(&noise, 0)?;
            timed(m, repeat, || head.sample(&cond, &noise))?
        }
        None => 0.0,
    };
    let track_step_ms = if m.can_track() {
        timed(m, repeat, || {
            let img = decode_image(&jpeg, ImageLimits::default())?;
            let mut new = vec![img];
            new.extend(images.iter().skip(1).cloned());
            let cur = m.encode_images(&new)?.frames()?;
            let reqs: Vec<_> = cur
                .iter()
                .enumerate()
                .map(|(b, c)| TrackRequest {
                    history: history.as_slice(),
                    current: c,
                    instruction,
                    noise: Noise::Seed(b as u64),
                })
                .collect();
            m.track_batch(&reqs)
        })?
    } else {
        0.0
    };
    let vqa_token_ms = {
        let mut cache = KvCache::default();
        let prefix = embeds[0].unsqueeze(0)?;
        m.llm().forward_embeds(&prefix, &mut cache)?;
        // Any id the vocabulary has: the end-of-sequence token's.
        let tok = m.llm().embed(&[m.config.llm.eos_token_id])?.unsqueeze(0)?;
        timed(m, repeat, || {
            let mut c = cache.clone();
            let h = m.llm().forward_embeds(&tok, &mut c)?;
            Ok(m.llm().logits(&h)?.argmax(candle_core::D::Minus1)?)
        })?
    };
    Ok(ProfileReport {
        model: args.model.clone(),
        device: crate::engine::device_name(m.device()),
        dtype: m.dtype_name().to_string(),
        quantize: args.quantize,
        vision_layers: m.config.vision.num_layers,
        llm_layers: m.config.llm.num_hidden_layers,
        batch,
        repeat,
        prompt_tokens: prompt.len(),
        load_s,
        decode_ms,
        vision_per_frame_ms: vision_ms / batch as f64,
        projector_ms,
        llm_prefill_ms,
        head_ms,
        track_step_ms,
        vqa_token_ms,
        peak_rss_mib: peak_rss_mib(),
        gpu_used_mib: gpu_used_mib(m.device()).map(|now| GPU_USED_MAX.with(|g| g.get()).max(now)),
        threads: std::env::var("RAYON_NUM_THREADS")
            .ok()
            .and_then(|v| v.parse().ok()),
        cpu_kernel: m.cpu_kernel().map(|k| k.name().to_string()),
    })
}

/// `trackvla profile`: [`profile`] printed as JSON or a table.
pub fn profile_main(args: ProfileArgs) -> anyhow::Result<()> {
    for r in profile(&args)? {
        print_report(&r, args.json)?;
    }
    Ok(())
}

fn print_report(r: &ProfileReport, json: bool) -> anyhow::Result<()> {
    if json {
        println!("{}", serde_json::to_string(r)?);
        return Ok(());
    }
    println!(
        "{} on {} ({}{}{}), {} vision + {} LLM layers, batch {}, {} prompt tokens, median of {}:",
        r.model,
        r.device,
        r.dtype,
        r.cpu_kernel
            .as_ref()
            .map_or(String::new(), |k| format!(" packed for {k}")),
        r.quantize.map_or(String::new(), |q| format!(", LLM {q:?}")),
        r.vision_layers,
        r.llm_layers,
        r.batch,
        r.prompt_tokens,
        r.repeat
    );
    for (name, v) in [
        ("decode + preprocess", r.decode_ms),
        ("vision, per frame", r.vision_per_frame_ms),
        ("projector + embeddings", r.projector_ms),
        ("LLM prefill", r.llm_prefill_ms),
        ("action head", r.head_ms),
        ("track step", r.track_step_ms),
        ("VQA token", r.vqa_token_ms),
    ] {
        println!("  {name:<24} {v:>10.2} ms");
    }
    println!(
        "  load {:.1} s, peak RSS {:.0} MiB{}",
        r.load_s,
        r.peak_rss_mib,
        r.gpu_used_mib.map_or(String::new(), |g| format!(
            ", GPU memory in use ≤ {g:.0} MiB"
        ))
    );
    Ok(())
}
