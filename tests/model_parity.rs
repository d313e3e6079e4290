//! Every SPEC §3 dump tensor and the VQA token ids against the PyTorch
//! references of `tools/gen_fixtures.py` (transformers, timm, torch pooling,
//! diffusers schedule, a direct transcription of the head). Tolerance: max
//! relative error (max |Δ| / max |ref|) ≤ 1e-4 in f32; f16 compute ≤ 3e-2;
//! bf16 compute ≤ 0.15 (`trackvla::bench::parity::bound`, which `trackvla
//! parity` applies on any device).

mod common;

use candle_core::{DType, Device, Tensor};
use common::*;
use trackvla::model::loader::{load_model, LoadOptions};
use trackvla::model::preprocess::{decode_image, ImageLimits, Preprocessor};
use trackvla::model::{track_dump, Noise, TrackVla};

const F32_TOL: f32 = 1e-4;

fn load(dir: &str, dtype: DType) -> TrackVla {
    let p = fixtures().join(dir);
    // bf16 here is candle's (every tensor bf16); the packed CPU kernel's
    // bf16 has its tests in tests/cpu_bf16.rs.
    let opts = LoadOptions {
        dtype,
        cpu_kernel: None,
        ..Default::default()
    };
    load_model(p.to_str().unwrap(), &opts).unwrap_or_else(|e| panic!("loading {dir}: {e}"))
}

fn text(case: &serde_json::Value, key: &str) -> String {
    case[key].as_str().unwrap().to_string()
}

/// Runs a tracking case and compares every dump tensor.
fn check_track(name: &str, dtype: DType, tol: f32) {
    let case = case(name);
    let exp = expected(case["expected"].as_str().unwrap());
    let m = load(case["checkpoint"].as_str().unwrap(), dtype);
    let enc = m.encode_images(&case_frames(&case)).unwrap();
    let toks = enc.frames().unwrap();
    let (cur, hist) = toks.split_last().unwrap();
    let noise = Noise::Given(exp["action.noise"].clone());
    let out = m
        .track(hist, cur, &text(&case, "instruction"), &noise)
        .unwrap();
    let dump = track_dump(&enc, &out).unwrap();
    assert_eq!(
        ids(&dump["prompt.token_ids"]),
        ids(&exp["prompt.token_ids"]),
        "{name}: prompt ids"
    );
    for key in [
        "vision.pixel_values",
        "vision.patch_features",
        "pool.coarse",
        "pool.fine",
        "llm.input_embeds",
        "llm.last_hidden",
        "action.noise",
        "action.trajectories",
        "action.scores",
        "action.best",
    ] {
        // Large vision tensors are left out of some fixtures; the case says which.
        let Some(want) = exp.get(key) else {
            let omitted = case["omitted"]
                .as_array()
                .is_some_and(|o| o.iter().any(|k| k == key));
            assert!(omitted, "{name}: fixture lacks {key}");
            continue;
        };
        assert_close(&format!("{name} {key}"), &dump[key], want, tol);
    }
    // The best anchor is the fixture's (scores are far enough apart in these
    // fixtures for f32 and f16; bf16's error is of the order of the gaps, so
    // there the scores' bound above is the check).
    if dtype == DType::BF16 {
        return;
    }
    let want_best = exp["action.scores"]
        .argmax(0)
        .unwrap()
        .to_scalar::<u32>()
        .unwrap() as usize;
    assert_eq!(out.best_index, want_best, "{name}: best anchor");
}

#[test]
fn preprocess_png_matches_pil_exactly() {
    let exp = expected("expected/preprocess_nonsquare.safetensors");
    let bytes = std::fs::read(fixtures().join("frames/000.png")).unwrap();
    let img = decode_image(&bytes, ImageLimits::default()).unwrap();
    let m = load("ckpt-f32", DType::F32);
    let px = Preprocessor::new(&m.config.vision)
        .forward(&img, &Device::Cpu)
        .unwrap();
    // Lossless input and a bit-exact Pillow resampler: only float rounding of the normalisation.
    assert_close(
        "png pixel_values",
        &px.unsqueeze(0).unwrap(),
        &exp["png.pixel_values"],
        1e-6,
    );
}

#[test]
fn preprocess_nonsquare_jpeg_matches_pil() {
    let exp = expected("expected/preprocess_nonsquare.safetensors");
    let bytes = std::fs::read(fixtures().join("frames/nonsquare.jpg")).unwrap();
    let img = decode_image(&bytes, ImageLimits::default()).unwrap();
    assert!(img.width() != img.height());
    let m = load("ckpt-f32", DType::F32);
    let px = Preprocessor::new(&m.config.vision)
        .forward(&img, &Device::Cpu)
        .unwrap();
    let want = &exp["vision.pixel_values"];
    // JPEG decoders (zune-jpeg here, libjpeg-turbo in PIL) differ by a few
    // levels in places; bound the difference in [0,1] pixel units.
    let std = Tensor::new(&m.config.vision.image_std, &Device::Cpu)
        .unwrap()
        .reshape((1, 3, 1, 1))
        .unwrap();
    let diff = (px.unsqueeze(0).unwrap() - want)
        .unwrap()
        .broadcast_mul(&std)
        .unwrap()
        .abs()
        .unwrap();
    let max = diff
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    let mean = diff.mean_all().unwrap().to_scalar::<f32>().unwrap();
    assert!(max <= 12.0 / 255.0, "max pixel difference {max} > 12/255");
    assert!(mean <= 1.0 / 255.0, "mean pixel difference {mean} > 1/255");
}

#[test]
fn track_short_history_f32() {
    check_track("track_short", DType::F32, F32_TOL);
}

#[test]
fn track_long_history_uses_last_window_f32() {
    let case = case("track_long");
    assert!(
        case["frames"].as_array().unwrap().len() > 33,
        "the case must exceed the window"
    );
    check_track("track_long", DType::F32, F32_TOL);
}

#[test]
fn bf16_sharded_checkpoint_f32_compute() {
    check_track("bf16_track", DType::F32, F32_TOL);
}

#[test]
fn bf16_sharded_checkpoint_f16_compute() {
    check_track("bf16_track", DType::F16, 3e-2);
}

#[test]
fn bf16_sharded_checkpoint_bf16_compute() {
    // The default compute dtype on CUDA; on the CPU it is chosen explicitly.
    check_track(
        "bf16_track",
        DType::BF16,
        trackvla::bench::parity::bound(DType::BF16),
    );
}

fn check_vqa(name: &str) {
    let case = case(name);
    let exp = expected(case["expected"].as_str().unwrap());
    let mut m = load(case["checkpoint"].as_str().unwrap(), DType::F32);
    m.config.max_new_tokens = case["max_new_tokens"].as_u64().unwrap() as usize;
    let enc = m.encode_images(&case_frames(&case)).unwrap();
    assert_close(
        &format!("{name} patch_features"),
        &enc.patch_features,
        &exp["vision.patch_features"],
        F32_TOL,
    );
    assert_close(
        &format!("{name} pool.coarse"),
        &enc.coarse,
        &exp["pool.coarse"],
        F32_TOL,
    );
    let out = m
        .vqa(&enc.frames().unwrap(), &text(&case, "question"))
        .unwrap();
    assert_eq!(
        out.prompt_ids,
        ids(&exp["prompt.token_ids"]),
        "{name}: prompt ids"
    );
    assert_close(
        &format!("{name} input_embeds"),
        &out.input_embeds,
        &exp["llm.input_embeds"],
        F32_TOL,
    );
    let want: Vec<u32> = ids(&exp["vqa.answer_ids"])
        .into_iter()
        .map(|i| i as u32)
        .collect();
    assert!(!want.is_empty());
    assert_eq!(out.answer_ids, want, "{name}: greedy answer ids");
}

#[test]
fn vqa_greedy_ids_match_transformers() {
    check_vqa("vqa");
}

#[test]
fn uninavid_folder_with_pth_tower_and_sentencepiece_only() {
    assert!(!fixtures().join("uninavid/tokenizer.json").exists());
    check_vqa("uninavid_vqa");
    let m = load("uninavid", DType::F32);
    assert!(!m.can_track(), "Uni-NaVid has no action head");
}

#[test]
fn batched_tracking_equals_one_at_a_time() {
    let m = load("ckpt-f32", DType::F32);
    let imgs: Vec<_> = (0..36)
        .map(|i| {
            let b = std::fs::read(fixtures().join(format!("frames/{i:03}.png"))).unwrap();
            decode_image(&b, ImageLimits::default()).unwrap()
        })
        .collect();
    let f = m.encode_images(&imgs).unwrap().frames().unwrap();
    let reqs = [
        (&f[0..0], &f[0], "Follow the person", Noise::Zero),
        (
            &f[1..5],
            &f[5],
            "Follow the woman in the red shirt",
            Noise::Seed(1),
        ),
        (
            &f[0..35],
            &f[35],
            "Follow the man in the black suit and the blue pants",
            Noise::Seed(2),
        ),
    ];
    let batch: Vec<_> = reqs
        .iter()
        .map(|(h, c, i, n)| trackvla::model::TrackRequest {
            history: h,
            current: c,
            instruction: i,
            noise: n.clone(),
        })
        .collect();
    let outs = m.track_batch(&batch).unwrap();
    assert_eq!(outs.len(), 3);
    for ((h, c, i, n), b) in reqs.iter().zip(&outs) {
        let one = m.track(h, c, i, n).unwrap();
        assert_eq!(one.prompt_ids, b.prompt_ids);
        assert_close(
            "batched last_hidden",
            &b.last_hidden,
            &one.last_hidden,
            1e-5,
        );
        assert_close(
            "batched trajectories",
            &b.trajectories,
            &one.trajectories,
            1e-5,
        );
        assert_eq!(one.best_index, b.best_index);
    }
}
