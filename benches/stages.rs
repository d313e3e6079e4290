//! Per-stage criterion benches on the tiny config and on "wide"
//! configs with the full model's layer widths but few layers, so the cost of
//! the 7B model can be projected per layer (docs/PERFORMANCE.md).
//!
//! `cargo bench --bench stages` (all), or filter: `cargo bench --bench stages -- tiny/`.

use std::time::Duration;

use candle_core::{DType, Tensor};
use criterion::{criterion_group, criterion_main, Criterion};
use trackvla::model::llama::KvCache;
use trackvla::model::loader::{load_model, LoadOptions, Quantize};
use trackvla::model::preprocess::{decode_image, ImageLimits};
use trackvla::model::{Noise, TrackVla};

/// A 640×480 camera-like JPEG (q80), the size a GO2 sends.
fn jpeg_frame() -> Vec<u8> {
    let img = image::RgbImage::from_fn(640, 480, |x, y| {
        image::Rgb([(x % 256) as u8, (y % 256) as u8, ((x * y) % 251) as u8])
    });
    let mut out = Vec::new();
    let enc = image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 80);
    img.write_with_encoder(enc).expect("jpeg encode");
    out
}

/// The tracking prompt of a full window: 32 history frames + the current one.
fn track_inputs(m: &TrackVla) -> (Vec<trackvla::model::FrameTokens>, Tensor) {
    let img = decode_image(&jpeg_frame(), ImageLimits::default()).expect("decode");
    let enc = m.encode_images(std::slice::from_ref(&img)).expect("encode");
    let f = enc.frames().expect("frames").remove(0);
    let hist = vec![f.clone(); m.config.history_frames];
    let p = m
        .prompts()
        .track(hist.len(), "Follow the man in the black suit")
        .expect("prompt");
    let coarse: Vec<&Tensor> = hist.iter().map(|h| &h.coarse).collect();
    let emb = m.input_embeds(&p, &coarse, Some(&f.fine)).expect("embeds");
    let mut all = hist;
    all.push(f);
    (all, emb)
}

fn stage_benches(c: &mut Criterion, name: &str, m: &TrackVla, samples: usize) {
    let mut g = c.benchmark_group(name);
    g.sample_size(samples.max(10));
    g.warm_up_time(Duration::from_millis(500));
    g.measurement_time(Duration::from_secs(3));
    let jpeg = jpeg_frame();
    g.bench_function("decode+preprocess 640x480 jpeg", |b| {
        b.iter(|| {
            let img = decode_image(&jpeg, ImageLimits::default()).expect("decode");
            m.preprocess(std::slice::from_ref(&img))
                .expect("preprocess")
        })
    });
    let img = decode_image(&jpeg, ImageLimits::default()).expect("decode");
    let px = m.preprocess(std::slice::from_ref(&img)).expect("px");
    g.bench_function("vision tower 1 frame", |b| {
        b.iter(|| m.encode_pixels(px.clone()).expect("vision"))
    });
    let (frames, emb) = track_inputs(m);
    g.bench_function("projector 32x4 coarse + 64 fine", |b| {
        b.iter(|| {
            let coarse: Vec<&Tensor> = frames[..32].iter().map(|f| &f.coarse).collect();
            let p = m.prompts().track(32, "Follow the person").expect("prompt");
            m.input_embeds(&p, &coarse, Some(&frames[32].fine))
                .expect("embeds")
        })
    });
    let l = emb.dim(0).expect("len");
    g.bench_function(format!("llm prefill {l} tokens"), |b| {
        b.iter(|| {
            let mut cache = KvCache::default();
            m.llm()
                .forward_embeds(&emb.unsqueeze(0).expect("u"), &mut cache)
                .expect("llm")
        })
    });
    let cond = Tensor::zeros((1, m.config.llm.hidden_size), m.dtype(), m.device()).expect("cond");
    if let Some(head) = m.action_head() {
        let noise = m
            .noise(&Noise::Seed(0))
            .expect("noise")
            .unsqueeze(0)
            .expect("u");
        g.bench_function("action head 2 DDIM steps", |b| {
            b.iter(|| head.sample(&cond, &noise).expect("head"))
        });
    }
    // One decode step with a KV cache after the tracking-length prefix.
    let mut cache = KvCache::default();
    m.llm()
        .forward_embeds(&emb.unsqueeze(0).expect("u"), &mut cache)
        .expect("prefill");
    let tok = m
        .llm()
        .embed(&[29889])
        .expect("embed")
        .unsqueeze(0)
        .expect("u");
    g.bench_function("vqa decode 1 token (kv cache)", |b| {
        b.iter(|| {
            let mut c = cache.clone();
            let h = m.llm().forward_embeds(&tok, &mut c).expect("step");
            m.llm().logits(&h).expect("logits")
        })
    });
    g.bench_function("track step (1 new frame, full window)", |b| {
        b.iter(|| {
            let enc = m.encode_pixels(px.clone()).expect("vision");
            let cur = enc.frames().expect("f").remove(0);
            m.track(
                &frames[..32],
                &cur,
                "Follow the man in the black suit",
                &Noise::Seed(0),
            )
            .expect("track")
        })
    });
    g.finish();
}

// Presets through `load_model`: seeded random weights as plain tensors, the
// serving path (random *variables* would run the differentiable training ops).
fn tiny(c: &mut Criterion) {
    let m = load_model("tiny", &LoadOptions::default()).expect("model");
    stage_benches(c, "tiny", &m, 30);
}

fn wide(c: &mut Criterion) {
    for (name, dtype, q) in [
        ("wide1-f32", DType::F32, None),
        ("wide1-f16", DType::F16, None),
        ("wide1-q8_0", DType::F32, Some(Quantize::Q8_0)),
        ("wide1-bf16", DType::BF16, None),
    ] {
        let opts = LoadOptions {
            dtype,
            vision_layers: Some(1),
            llm_layers: Some(1),
            ..Default::default()
        };
        let mut m = load_model("trackvla-7b", &opts).expect("wide model");
        if let Some(q) = q {
            m.quantize_llm(q.ggml()).expect("quantize");
        }
        stage_benches(c, name, &m, 10);
    }
}

/// One linear layer at the 7B's shapes (rows × in → out): candle's f32
/// matmul against the packed bf16 kernel of this CPU (if it has one).
fn matmul(c: &mut Criterion) {
    use candle_core::{Device, Module};
    use trackvla::model::linear::Linear;
    let mut g = c.benchmark_group("matmul");
    g.sample_size(10).warm_up_time(Duration::from_secs(1));
    for (rows, din, dout) in [
        (276, 4096, 4096),
        (276, 4096, 11008),
        (276, 11008, 4096),
        (257, 1408, 4224),
        (257, 1408, 6144),
        (1, 4096, 11008),
        (1, 4096, 32000),
    ] {
        let w = Tensor::randn(0f32, 0.02, (dout, din), &Device::Cpu).expect("w");
        let x = Tensor::randn(0f32, 1.0, (rows, din), &Device::Cpu).expect("x");
        let dense = Linear::dense(w.clone(), None);
        g.bench_function(format!("f32 {rows}x{din}->{dout}"), |b| {
            b.iter(|| dense.forward(&x).expect("forward"))
        });
        if let Some(k) = trackvla::model::packed::detect() {
            let packed = Linear::packed(&w, None, k).expect("pack");
            g.bench_function(format!("bf16 {} {rows}x{din}->{dout}", k.name()), |b| {
                b.iter(|| packed.forward(&x).expect("forward"))
            });
        }
    }
}

criterion_group!(benches, tiny, wide, matmul);
criterion_main!(benches);
