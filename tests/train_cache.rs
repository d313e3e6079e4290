//! `trackvla train --data-cache DIR` end to end: a run that loads the cached
//! aggregate trains the same checkpoint as the run that collected it, and it
//! really reads the cache (a corrupt one is an error, not a silent re-collection);
//! `--history-frames` trains and saves a shorter window from the same cache.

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
    // `--history-frames` applies after the collection: the same cache hits
    // (not rewritten), and the model trained and saved has the short window.
    let items = std::fs::read(cache.join("items.json")).expect("items");
    let mut short_args = args(&root.join("short"), &cache);
    short_args.history_frames = 2;
    train_main(short_args).expect("short-history run");
    assert!(
        std::fs::read(cache.join("items.json")).expect("items") == items,
        "--history-frames changed the cache key"
    );
    let config = |d: &std::path::Path| -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(d.join("config.json")).expect("config"))
            .expect("config json")
    };
    assert_eq!(config(&root.join("short"))["history_frames"], 2);
    assert_eq!(config(&first)["history_frames"], 32);
    assert!(
        weights(&root.join("short")) != weights(&first),
        "a 2-frame window trained the 32-frame run's weights"
    );
    assert_eq!(
        meta(&root.join("short"))["vqa_samples"],
        meta(&first)["vqa_samples"]
    );
    // The second run read the cache: with its tokens cut short it fails.
    let tokens = cache.join("tokens.safetensors");
    let bytes = std::fs::read(&tokens).expect("tokens");
    std::fs::write(&tokens, &bytes[..bytes.len() / 2]).expect("truncate");
    assert!(train_main(args(&root.join("third"), &cache)).is_err());
    std::fs::remove_dir_all(&root).expect("clean up");
}
