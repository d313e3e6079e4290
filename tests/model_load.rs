//! Loading: parameter counts of the full configuration, and clear errors for
//! missing or mis-shaped tensors, bad paths, bad configs and bad images.

mod common;

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor};
use common::fixtures;
use trackvla::config::TrackVlaConfig;
use trackvla::model::loader::{load_model, parameter_counts, LoadOptions};
use trackvla::model::preprocess::{decode_image, ImageLimits};
use trackvla::Error;

#[test]
fn full_config_parameter_counts_match_the_paper() {
    let cfg = TrackVlaConfig::preset("trackvla-7b").expect("preset");
    let counts: HashMap<String, usize> = parameter_counts(&cfg).unwrap().into_iter().collect();
    for (k, v) in &counts {
        eprintln!("{k}: {v} ({:.3} B)", *v as f64 / 1e9);
    }
    let b = |k: &str| counts[k] as f64 / 1e9;
    assert!(
        (0.98..1.02).contains(&b("vision")),
        "vision {}",
        b("vision")
    );
    assert!((6.70..6.76).contains(&b("llm")), "llm {}", b("llm"));
    let head_m = counts["action_head"] as f64 / 1e6;
    assert!((85.0..93.0).contains(&head_m), "action head {head_m} M");
    // The small head of the paper: H 384, 6 layers → ≈ 13 M.
    let mut small = cfg.clone();
    if let Some(a) = small.action_head.as_mut() {
        a.hidden_size = 384;
        a.num_layers = 6;
        a.num_heads = 4;
    }
    let c: HashMap<String, usize> = parameter_counts(&small).unwrap().into_iter().collect();
    let small_m = c["action_head"] as f64 / 1e6;
    assert!((11.5..14.5).contains(&small_m), "small head {small_m} M");
}

fn copy_ckpt(edit: impl FnOnce(&mut HashMap<String, Tensor>)) -> tempfile::TempDir {
    let src = fixtures().join("ckpt-f32");
    let dir = tempfile::tempdir().unwrap();
    for f in ["config.json", "tokenizer.json"] {
        std::fs::copy(src.join(f), dir.path().join(f)).unwrap();
    }
    let mut t =
        candle_core::safetensors::load(src.join("model.safetensors"), &Device::Cpu).unwrap();
    edit(&mut t);
    candle_core::safetensors::save(&t, dir.path().join("model.safetensors")).unwrap();
    dir
}

fn load_err(dir: &std::path::Path) -> Error {
    match load_model(dir.to_str().unwrap(), &LoadOptions::default()) {
        Ok(_) => panic!("loading {} should fail", dir.display()),
        Err(e) => e,
    }
}

#[test]
fn missing_tensor_names_tensor_and_file() {
    let name = "model.layers.1.self_attn.k_proj.weight";
    let dir = copy_ckpt(|t| {
        t.remove(name);
    });
    let e = load_err(dir.path());
    let msg = e.to_string();
    assert!(matches!(e, Error::MissingTensor { .. }), "{msg}");
    assert!(
        msg.contains(name) && msg.contains("model.safetensors"),
        "{msg}"
    );
}

#[test]
fn misshaped_tensor_names_tensor_file_and_shapes() {
    let name = "model.action_head.cond_proj.weight";
    let dir = copy_ckpt(|t| {
        t.insert(
            name.to_string(),
            Tensor::zeros((7, 5), DType::F32, &Device::Cpu).unwrap(),
        );
    });
    let e = load_err(dir.path());
    let msg = e.to_string();
    match &e {
        Error::TensorShape {
            name: n, actual, ..
        } => {
            assert_eq!(n, name);
            assert_eq!(actual, &vec![7, 5]);
        }
        _ => panic!("expected a shape error, got {msg}"),
    }
    assert!(msg.contains("model.safetensors"), "{msg}");
}

#[test]
fn missing_vision_tower_without_pth_is_an_error() {
    let dir = copy_ckpt(|t| t.retain(|k, _| !k.starts_with("model.vision_tower.")));
    let msg = load_err(dir.path()).to_string();
    assert!(
        msg.contains("model.vision_tower.") && msg.contains("is missing"),
        "{msg}"
    );
}

#[test]
fn bad_model_path_and_bad_config_are_errors() {
    let e = load_model("/no/such/checkpoint", &LoadOptions::default())
        .err()
        .unwrap();
    assert!(matches!(e, Error::UnknownModel(_)), "{e}");
    let dir = copy_ckpt(|_| {});
    std::fs::write(dir.path().join("config.json"), "{\"vision\": 3}").unwrap();
    let e = load_err(dir.path());
    assert!(matches!(e, Error::Config { .. }), "{e}");
    // A structurally wrong config: pooling grid that does not divide 16.
    let mut cfg: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(fixtures().join("ckpt-f32/config.json")).unwrap(),
    )
    .unwrap();
    cfg["pooling"]["fine_grid"] = 5.into();
    std::fs::write(dir.path().join("config.json"), cfg.to_string()).unwrap();
    let e = load_err(dir.path());
    assert!(e.to_string().contains("fine_grid"), "{e}");
    // No tokenizer at all.
    std::fs::copy(
        fixtures().join("ckpt-f32/config.json"),
        dir.path().join("config.json"),
    )
    .unwrap();
    std::fs::remove_file(dir.path().join("tokenizer.json")).unwrap();
    let _ = load_err(dir.path());
}

#[test]
fn bad_images_are_errors() {
    let lim = ImageLimits::default();
    assert!(matches!(
        decode_image(b"not an image", lim),
        Err(Error::Image(_))
    ));
    let jpg = std::fs::read(fixtures().join("frames/nonsquare.jpg")).unwrap();
    // Truncated JPEG: header intact, entropy data cut off.
    let cut = &jpg[..jpg.len() / 3];
    assert!(decode_image(cut, lim).is_err());
    let tiny = ImageLimits {
        min_side: 8,
        max_side: 64,
        ..lim
    };
    assert!(matches!(
        decode_image(&jpg, tiny),
        Err(Error::ImageSize { .. })
    ));
    assert!(decode_image(&jpg, lim).is_ok());
}

#[test]
fn preset_and_prompt_errors() {
    let m = load_model("tiny", &LoadOptions::default()).unwrap();
    let img = image::RgbImage::from_pixel(64, 48, image::Rgb([90, 120, 30]));
    let enc = m.encode_images(&[img]).unwrap();
    let f = enc.frames().unwrap();
    let noise = trackvla::model::Noise::Zero;
    assert!(matches!(
        m.track(&[], &f[0], "", &noise),
        Err(Error::Invalid(_))
    ));
    assert!(matches!(
        m.track(&[], &f[0], "go <image_sep> now", &noise),
        Err(Error::SpecialToken { .. })
    ));
    let long = "follow the person ".repeat(800);
    assert!(matches!(
        m.track(&[], &f[0], &long, &noise),
        Err(Error::PromptTooLong { .. })
    ));
    let out = m.track(&[], &f[0], "Follow the person", &noise).unwrap();
    assert_eq!(out.best.len(), 10);
    assert!(out.best.iter().flatten().all(|v| v.is_finite()));
}
