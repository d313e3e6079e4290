//! `trackvla train --data-cache DIR` end to end: a run that loads the cached
//! aggregate trains the same checkpoint as the run that collected it, and it
//! really reads the cache (a corrupt one is an error, not a silent re-collection).

use clap::Parser;
use trackvla::train::cli::{train_main, TrainArgs};

#[derive(Parser)]
struct Cli {
    #[command(flatten)]
    args: TrainArgs,
}

fn args(out: &std::path::Path, cache: &std::path::Path) -> TrainArgs {
    let tower = concat!(env!("CARGO_MANIFEST_DIR"), "/weights/tiny");
    let argv = [
        "train",
        "--out",
        &out.to_string_lossy(),
        "--seed",
        "3",
        "--tasks",
        "stt,dt",
        "--episodes",
        "1",
        "--max-steps",
        "40",
        "--val-episodes",
        "1",
        "--steps",
        "3",
        "--batch",
        "2",
        "--vqa-frames",
        "4",
        "--val-every",
        "0",
        "--lambda",
        "1",
        "--tower",
        tower,
        "--data-cache",
        &cache.to_string_lossy(),
    ];
    Cli::parse_from(argv.iter().map(|s| s.to_string())).args
}

#[test]
fn a_cached_aggregate_trains_the_same_checkpoint() {
    let root = std::env::temp_dir().join(format!("trackvla-cache-e2e-{}", std::process::id()));
    let cache = root.join("cache");
    let (first, second) = (root.join("first"), root.join("second"));
    train_main(args(&first, &cache)).expect("collecting run");
    assert!(cache.join("items.json").exists() && cache.join("tokens.safetensors").exists());
    train_main(args(&second, &cache)).expect("cached run");
    let weights =
        |d: &std::path::Path| std::fs::read(d.join("model.safetensors")).expect("weights");
    assert!(
        weights(&first) == weights(&second),
        "the cached run trained other weights"
    );
    let meta = |d: &std::path::Path| -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(d.join("train_meta.json")).expect("meta"))
            .expect("meta json")
    };
    for k in ["frames", "track_samples", "vqa_samples", "val_samples"] {
        assert_eq!(meta(&first)[k], meta(&second)[k], "{k}");
    }
    // The second run read the cache: with its tokens cut short it fails.
    let tokens = cache.join("tokens.safetensors");
    let bytes = std::fs::read(&tokens).expect("tokens");
    std::fs::write(&tokens, &bytes[..bytes.len() / 2]).expect("truncate");
    assert!(train_main(args(&root.join("third"), &cache)).is_err());
    std::fs::remove_dir_all(&root).expect("clean up");
}
