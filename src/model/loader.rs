//! Resolves `--model` into a loaded [`TrackVla`]: a SPEC §2 checkpoint folder,
//! a Uni-NaVid / LLaVA-style HF folder, or a preset name (random weights).
//!
//! Weight files are found in this order: `model.safetensors.index.json`
//! (shards), `model.safetensors`, `pytorch_model.bin.index.json` (shards),
//! `pytorch_model.bin`. When the files hold no `model.vision_tower.*`
//! tensors, the vision tower is read from a LAVIS `eva_vit_g.pth`: the path
//! in config key `vision_tower_file` (ours, optional) or `mm_vision_tower`
//! (LLaVA), relative to the folder, else `eva_vit_g.pth` in the folder.
//! With the optional config key `llm_gguf` (a path relative to the folder)
//! the LLM is read from that llama.cpp GGUF file, quantized as stored.

use std::path::{Path, PathBuf};

use candle_core::{DType, Device};
use serde_json::Value;

use crate::config::{
    LlmConfig, PoolingConfig, ProjectorConfig, ProjectorType, TrackVlaConfig, VisionConfig,
};
use crate::error::{Error, Result};
use crate::model::packed::Kernel;
use crate::model::{tokenizer, TrackVla};
use crate::weights::Weights;

/// The tokenizer embedded for presets: the Vicuna vocabulary with the markers.
pub const PRESET_TOKENIZER: &[u8] = include_bytes!("../../weights/vicuna-tokenizer/tokenizer.json");

/// Options that apply to any source.
#[derive(Debug, Clone)]
pub struct LoadOptions {
    /// Compute dtype; stored tensors are converted at load (bf16 → this).
    /// The default is f32 on any device: `--dtype auto` is resolved by the
    /// commands ([`crate::device::DtypeArg::resolve`]), so library users and
    /// tests get the dtype they name.
    pub dtype: DType,
    pub device: Device,
    /// Seed of a preset's random weights.
    pub seed: u64,
    /// Quantize the LLM's linear layers after loading.
    pub quantize: Option<Quantize>,
    /// Use only the first N vision blocks (profiling: per-layer cost at full
    /// width without the memory of every layer); `None` = the config's.
    pub vision_layers: Option<usize>,
    /// Use only the first N LLM layers (as `vision_layers`).
    pub llm_layers: Option<usize>,
    /// The CPU's packed bf16 kernel that `dtype: BF16` on the CPU uses
    /// ([`crate::model::packed`]); `None` runs bf16 through candle. The
    /// default is [`crate::model::packed::kernel`] (this CPU's, unless
    /// `TRACKVLA_CPU_KERNELS=candle`).
    pub cpu_kernel: Option<Kernel>,
}

impl LoadOptions {
    /// `cfg` with the layer counts of [`LoadOptions::vision_layers`] /
    /// [`LoadOptions::llm_layers`] (each at most the config's own).
    pub fn truncate(&self, mut cfg: TrackVlaConfig) -> TrackVlaConfig {
        if let Some(n) = self.vision_layers {
            cfg.vision.num_layers = n.min(cfg.vision.num_layers);
        }
        if let Some(n) = self.llm_layers {
            cfg.llm.num_hidden_layers = n.min(cfg.llm.num_hidden_layers);
        }
        cfg
    }

    /// The dtype the weights load in and the kernel their linear layers are
    /// packed for: bf16 on a CPU with the kernel is bf16 linear weights over
    /// f32 activations (f32 everything else); otherwise `dtype` throughout.
    pub fn weights_dtype(&self) -> (DType, Option<Kernel>) {
        match self.cpu_kernel {
            Some(k) if self.dtype == DType::BF16 && self.device.is_cpu() => (DType::F32, Some(k)),
            _ => (self.dtype, None),
        }
    }

    /// Empty file-backed weights for these options.
    fn file_weights(&self) -> Weights {
        let (dtype, pack) = self.weights_dtype();
        Weights::files(dtype, &self.device).with_packing(pack)
    }
}

pub use crate::device::parse_device;

/// Quantized LLM weights (`--quantize`).
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize, clap::ValueEnum,
)]
pub enum Quantize {
    #[serde(rename = "q8_0")]
    #[value(name = "q8_0")]
    Q8_0,
    #[serde(rename = "q4k")]
    Q4K,
}

impl Quantize {
    pub fn ggml(self) -> candle_core::quantized::GgmlDType {
        match self {
            Quantize::Q8_0 => candle_core::quantized::GgmlDType::Q8_0,
            Quantize::Q4K => candle_core::quantized::GgmlDType::Q4K,
        }
    }
}

impl Default for LoadOptions {
    fn default() -> Self {
        Self {
            dtype: DType::F32,
            device: Device::Cpu,
            seed: 0,
            quantize: None,
            vision_layers: None,
            llm_layers: None,
            cpu_kernel: crate::model::packed::kernel(),
        }
    }
}

fn io_err(path: &Path, e: std::io::Error) -> Error {
    Error::Io {
        path: path.to_path_buf(),
        source: e,
    }
}

fn read_json(path: &Path) -> Result<Value> {
    let text = std::fs::read_to_string(path).map_err(|e| io_err(path, e))?;
    serde_json::from_str(&text).map_err(|e| Error::Config {
        origin: path.display().to_string(),
        message: e.to_string(),
    })
}

/// Shard files named by an HF `*.index.json` weight map, in first-seen order.
fn shard_files(index: &Path) -> Result<Vec<PathBuf>> {
    let v = read_json(index)?;
    let map = v
        .get("weight_map")
        .and_then(|m| m.as_object())
        .ok_or_else(|| Error::Config {
            origin: index.display().to_string(),
            message: "no weight_map object".into(),
        })?;
    let dir = index.parent().unwrap_or(Path::new("."));
    let mut files: Vec<PathBuf> = Vec::new();
    for f in map.values().filter_map(|f| f.as_str()) {
        let p = dir.join(f);
        if !files.contains(&p) {
            files.push(p);
        }
    }
    Ok(files)
}

/// Adds the checkpoint's weight files to `w`.
fn add_weight_files(dir: &Path, w: &mut Weights) -> Result<()> {
    let st_index = dir.join("model.safetensors.index.json");
    let st = dir.join("model.safetensors");
    let bin_index = dir.join("pytorch_model.bin.index.json");
    let bin = dir.join("pytorch_model.bin");
    if st_index.exists() {
        for f in shard_files(&st_index)? {
            w.add_safetensors(&f, "")?;
        }
    } else if st.exists() {
        w.add_safetensors(&st, "")?;
    } else if bin_index.exists() {
        for f in shard_files(&bin_index)? {
            w.add_pth(&f, None, "")?;
        }
    } else if bin.exists() {
        w.add_pth(&bin, None, "")?;
    } else {
        return Err(Error::Weights {
            file: dir.display().to_string(),
            message: "no model.safetensors(.index.json) or pytorch_model.bin(.index.json)".into(),
        });
    }
    Ok(())
}

/// Adds a LAVIS `eva_vit_g.pth` when the weights have no vision tower.
fn add_vision_pth(dir: &Path, cfg: &Value, w: &mut Weights) -> Result<Option<PathBuf>> {
    if w.contains("model.vision_tower.cls_token") {
        return Ok(None);
    }
    let named = ["vision_tower_file", "mm_vision_tower"]
        .iter()
        .filter_map(|k| cfg.get(*k).and_then(|v| v.as_str()))
        .map(|p| dir.join(p))
        .find(|p| p.is_file());
    let path = named.unwrap_or_else(|| dir.join("eva_vit_g.pth"));
    if path.is_file() {
        w.add_pth(&path, None, "model.vision_tower.")?;
        Ok(Some(path))
    } else {
        // Uni-NaVid's shards also hold the frozen tower one level deeper.
        w.alias_prefix("model.vision_tower.vision_tower.", "model.vision_tower.");
        Ok(None)
    }
}

/// CLIP's normalisation (OpenAI values, as f32).
const CLIP_MEAN: [f32; 3] = [0.481_454_66, 0.457_827_5, 0.408_210_73];
const CLIP_STD: [f32; 3] = [0.268_629_54, 0.261_302_6, 0.275_777_1];

/// EVA ViT-g as LAVIS builds it for 224 px (SPEC §1.2).
fn eva_vit_g() -> VisionConfig {
    VisionConfig {
        image_size: 224,
        patch_size: 14,
        hidden_size: 1408,
        num_layers: 39,
        num_heads: 16,
        intermediate_size: 6144,
        layer_norm_eps: 1e-6,
        image_mean: CLIP_MEAN,
        image_std: CLIP_STD,
    }
}

/// A LLaVA / Uni-NaVid config.json (llama fields + `mm_*` keys at top level)
/// → our config. The vision tower's width, patch, image size and MLP size come
/// from the weights' shapes; its depth is the number of stored blocks (39 for
/// LAVIS' 40-block EVA ViT-g file) and its head count 16 (EVA ViT-g), unless
/// the optional keys `mm_vision_num_layers` / `mm_vision_num_heads` say otherwise. Optional
/// keys `history_frames` (32), `max_new_tokens` (64), `mm_fine_grid` (8) and
/// `mm_coarse_grid` (2) complete it. Such folders carry no action head.
fn llava_config(v: &Value, w: &Weights, origin: &str) -> Result<TrackVlaConfig> {
    let bad = |message: String| Error::Config {
        origin: origin.to_string(),
        message,
    };
    let llm: LlmConfig = serde_json::from_value(v.clone()).map_err(|e| bad(e.to_string()))?;
    if let Some(t) = v.get("mm_projector_type").and_then(|t| t.as_str()) {
        if t != "mlp2x_gelu" {
            return Err(bad(format!(
                "mm_projector_type {t} is not supported (mlp2x_gelu is)"
            )));
        }
    }
    let mut vision = eva_vit_g();
    let shape = |name: &str| -> Option<Vec<usize>> { w.shape_of(name) };
    if let Some(s) = shape("model.vision_tower.cls_token") {
        if let Some(c) = s.last() {
            vision.hidden_size = *c;
        }
    }
    if let Some(s) = shape("model.vision_tower.blocks.0.mlp.fc1.weight") {
        vision.intermediate_size = s[0];
    }
    if let Some(s) = shape("model.vision_tower.patch_embed.proj.weight") {
        if s.len() == 4 {
            vision.patch_size = s[2];
        }
    }
    if let Some(s) = shape("model.vision_tower.pos_embed") {
        let n = s.get(1).copied().unwrap_or(257).saturating_sub(1);
        let g = (n as f64).sqrt().round() as usize;
        vision.image_size = g * vision.patch_size;
    }
    let mut blocks = 0;
    while w.contains(&format!("model.vision_tower.blocks.{blocks}.norm1.weight")) {
        blocks += 1;
    }
    let get = |k: &str| v.get(k).and_then(|x| x.as_u64()).map(|x| x as usize);
    // LAVIS builds EVA ViT-g 39 blocks deep from the 40 stored in eva_vit_g.pth
    // (BLIP-2 drops the last block); any other tower uses every stored block.
    vision.num_layers = match get("mm_vision_num_layers") {
        Some(n) => n,
        None if vision.hidden_size == 1408 && blocks == 40 => 39,
        None if blocks > 0 => blocks,
        None => vision.num_layers,
    };
    vision.num_heads = get("mm_vision_num_heads").unwrap_or(16);
    if let Some(h) = v.get("mm_hidden_size").and_then(|h| h.as_u64()) {
        if h as usize != vision.hidden_size {
            return Err(bad(format!(
                "mm_hidden_size {h} differs from the vision tower width {}",
                vision.hidden_size
            )));
        }
    }
    let get = |k: &str, d: usize| {
        v.get(k)
            .and_then(|x| x.as_u64())
            .map(|x| x as usize)
            .unwrap_or(d)
    };
    let cfg = TrackVlaConfig {
        vision,
        pooling: PoolingConfig {
            fine_grid: get("mm_fine_grid", 8),
            coarse_grid: get("mm_coarse_grid", 2),
        },
        projector: ProjectorConfig {
            kind: ProjectorType::Mlp2xGelu,
        },
        llm,
        action_head: None,
        history_frames: get("history_frames", 32),
        max_new_tokens: get("max_new_tokens", 64),
    };
    cfg.validate(origin)?;
    Ok(cfg)
}

/// The LLM width of a preset or a checkpoint folder's config.json (SPEC §2
/// `llm.hidden_size`, or LLaVA's top-level `hidden_size`), without loading
/// anything else; `None` when it cannot be read (the load then says why).
pub fn llm_width(model: &str) -> Option<usize> {
    if let Some(cfg) = TrackVlaConfig::preset(model) {
        return Some(cfg.llm.hidden_size);
    }
    let raw = read_json(&Path::new(model).join("config.json")).ok()?;
    raw.get("llm")
        .and_then(|l| l.get("hidden_size"))
        .or_else(|| raw.get("hidden_size"))
        .and_then(|v| v.as_u64())
        .map(|w| w as usize)
}

/// Loads a model for inference from a folder or a preset name (seeded random
/// weights as plain tensors, [`Weights::random_frozen`]), then quantizes the
/// LLM if asked.
pub fn load_model(model: &str, opts: &LoadOptions) -> Result<TrackVla> {
    let path = Path::new(model);
    let mut m = if path.is_dir() {
        load_dir(path, opts)?
    } else if let Some(cfg) = TrackVlaConfig::preset(model) {
        let tok = tokenizers::Tokenizer::from_bytes(PRESET_TOKENIZER)
            .map_err(|e| Error::Tokenizer(e.to_string()))?;
        let (dtype, pack) = opts.weights_dtype();
        let weights = Weights::random_frozen(opts.seed, dtype, &opts.device).with_packing(pack);
        TrackVla::from_weights(opts.truncate(cfg), &weights, tok)?
    } else {
        return Err(Error::UnknownModel(model.to_string()));
    };
    if let (_, Some(kernel)) = opts.weights_dtype() {
        tracing::info!(
            kernel = kernel.name(),
            "linear layers packed in bf16 (f32 activations and accumulation)"
        );
    }
    if let Some(q) = opts.quantize {
        let n = m.quantize_llm(q.ggml())?;
        tracing::info!(kind = ?q, layers = n, "quantized LLM linear layers");
    }
    Ok(m)
}

/// A model with seeded random weights for `cfg` and the embedded tokenizer.
pub fn load_random(cfg: TrackVlaConfig, opts: &LoadOptions) -> Result<TrackVla> {
    let tok = tokenizers::Tokenizer::from_bytes(PRESET_TOKENIZER)
        .map_err(|e| Error::Tokenizer(e.to_string()))?;
    load_random_with_tokenizer(cfg, tok, opts)
}

/// A model to train: seeded random variables with fan-in scaled linear
/// layers (see [`Weights::random_init`]) and the given tokenizer.
pub fn load_for_training(
    cfg: TrackVlaConfig,
    tok: tokenizers::Tokenizer,
    opts: &LoadOptions,
) -> Result<TrackVla> {
    let weights = Weights::random_init(opts.seed, opts.dtype, &opts.device, true);
    TrackVla::from_weights(cfg, &weights, tok)
}

/// A model with seeded random weights (trainable variables) and the given tokenizer.
pub fn load_random_with_tokenizer(
    cfg: TrackVlaConfig,
    tok: tokenizers::Tokenizer,
    opts: &LoadOptions,
) -> Result<TrackVla> {
    let weights = Weights::random(opts.seed, opts.dtype, &opts.device);
    TrackVla::from_weights(cfg, &weights, tok)
}

/// Loads a checkpoint folder (SPEC §2 or LLaVA-style).
pub fn load_dir(dir: &Path, opts: &LoadOptions) -> Result<TrackVla> {
    let cfg_path = dir.join("config.json");
    let raw = read_json(&cfg_path)?;
    let origin = cfg_path.display().to_string();
    let mut weights = opts.file_weights();
    add_weight_files(dir, &mut weights)?;
    let pth = add_vision_pth(dir, &raw, &mut weights)?;
    let config = if raw.get("vision").is_some() {
        let text = serde_json::to_string(&raw).map_err(|e| Error::Config {
            origin: origin.clone(),
            message: e.to_string(),
        })?;
        TrackVlaConfig::from_json(&text, &origin)?
    } else {
        llava_config(&raw, &weights, &origin)?
    };
    let config = opts.truncate(config);
    let bytes = weights.file_bytes();
    if bytes > 256 << 20 {
        let bar = indicatif::ProgressBar::new(weights.len() as u64);
        bar.set_style(
            indicatif::ProgressStyle::with_template(
                "loading {msg} [{bar:40}] {pos}/{len} tensors {elapsed}",
            )
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
        );
        bar.set_message(format!("{:.1} GB", bytes as f64 / 1e9));
        // A server started by systemd or nohup has no terminal: log the load.
        crate::progress::log_unattended(&bar);
        weights.set_progress(bar);
    }
    let tok = tokenizer::load_tokenizer(dir)?;
    let gguf = raw
        .get("llm_gguf")
        .and_then(|v| v.as_str())
        .map(|p| dir.join(p));
    let llm = match &gguf {
        Some(p) => Some(crate::model::llama::Llama::from_gguf(
            p,
            &config.llm,
            opts.weights_dtype().0,
            &opts.device,
        )?),
        None => None,
    };
    let model = TrackVla::from_parts(config, &weights, tok, llm)?;
    weights.finish_progress();
    let unused = weights.unused();
    tracing::info!(
        dir = %dir.display(),
        vision_pth = ?pth,
        unused = unused.len(),
        "loaded checkpoint"
    );
    if !unused.is_empty() {
        tracing::warn!(first = ?&unused[..unused.len().min(5)], "tensors in the checkpoint that no stage uses");
    }
    Ok(model)
}

/// Writes a SPEC §2 folder (config.json, model.safetensors, tokenizer.json)
/// with seeded random weights for a preset name or config.json path.
pub fn write_random_checkpoint(config: &str, out: &Path, seed: u64, store: DType) -> Result<()> {
    let cfg = match TrackVlaConfig::preset(config) {
        Some(c) => c,
        None => TrackVlaConfig::from_file(Path::new(config))?,
    };
    let opts = LoadOptions {
        seed,
        ..Default::default()
    };
    let model = load_random(cfg, &opts)?;
    save_checkpoint(&model, PRESET_TOKENIZER, out, store)
}

/// Writes a model built from variables (random or trained) as a SPEC §2
/// folder: config.json, model.safetensors (tensors stored as `store`), and
/// `tokenizer_json` as tokenizer.json.
pub fn save_checkpoint(
    model: &TrackVla,
    tokenizer_json: &[u8],
    out: &Path,
    store: DType,
) -> Result<()> {
    std::fs::create_dir_all(out).map_err(|e| io_err(out, e))?;
    let map = model
        .var_map()
        .ok_or_else(|| Error::Invalid("only a model built from variables can be saved".into()))?;
    let data = map
        .data()
        .lock()
        .map_err(|_| Error::Invalid("variable map poisoned".into()))?;
    let mut tensors = std::collections::HashMap::new();
    for (k, v) in data.iter() {
        tensors.insert(k.clone(), v.as_tensor().detach().to_dtype(store)?);
    }
    let st = out.join("model.safetensors");
    candle_core::safetensors::save(&tensors, &st).map_err(|e| Error::Weights {
        file: st.display().to_string(),
        message: e.to_string(),
    })?;
    let cfg_path = out.join("config.json");
    let text =
        serde_json::to_string_pretty(&model.config).map_err(|e| Error::Invalid(e.to_string()))?;
    std::fs::write(&cfg_path, text).map_err(|e| io_err(&cfg_path, e))?;
    let tok_path = out.join("tokenizer.json");
    std::fs::write(&tok_path, tokenizer_json).map_err(|e| io_err(&tok_path, e))?;
    Ok(())
}

/// Parameter counts of a configuration by stage (vision, projector, llm,
/// action_head), from the same loaders the model uses, without allocating.
pub fn parameter_counts(cfg: &TrackVlaConfig) -> Result<Vec<(String, usize)>> {
    let weights = Weights::meta();
    let tok = tokenizers::Tokenizer::from_bytes(PRESET_TOKENIZER)
        .map_err(|e| Error::Tokenizer(e.to_string()))?;
    TrackVla::from_weights(cfg.clone(), &weights, tok)?;
    let mut stages: Vec<(String, usize)> = Vec::new();
    for (name, n) in weights.counts() {
        let stage = if name.starts_with("model.vision_tower.") {
            "vision"
        } else if name.starts_with("model.mm_projector.") {
            "projector"
        } else if name.starts_with("model.action_head.") {
            "action_head"
        } else {
            "llm"
        };
        match stages.iter_mut().find(|(s, _)| s == stage) {
            Some((_, c)) => *c += n,
            None => stages.push((stage.to_string(), n)),
        }
    }
    Ok(stages)
}
