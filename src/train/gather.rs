//! The collection stage of `trackvla train`: the expert episodes, each
//! DAgger checkpoint's drives (replayed from the drive cache where
//! recorded), the held-out episodes and the extra episodes, loaded from
//! their caches when the caches were written under the same key.

use std::sync::Arc;

use anyhow::Context;
use std::time::Instant;

use crate::model::loader::{load_for_training, load_model, LoadOptions, PRESET_TOKENIZER};
use crate::model::TrackVla;
use crate::progress::bar as progress;
use crate::train::data::{collect, encode_frames, CollectOptions, Collected, Student};
use crate::train::plan::{DaggerPlan, ExtraPlan, TrainPlan};
use crate::train::{aggregate, drives, FrameBank};

/// Steps per driver block of a DAgger episode (in the drive cache's key too).
const DAGGER_BLOCK: usize = 10;

/// The collection model: the config's architecture with the preset
/// vocabulary, whose frozen tower (reused from `--tower`, or drawn from the
/// seed and pre-trained later) encodes the frames.
pub struct Collector {
    pub model: TrackVla,
    /// The expert episodes' options, the base of every other collection's.
    pub copts: CollectOptions,
}

/// Everything collected, and the tokens when a cache held them.
pub struct Gathered {
    pub data: Collected,
    pub val: Collected,
    /// Training and held-out tokens loaded from `--data-cache`.
    pub cached_banks: Option<(FrameBank, FrameBank)>,
    /// Where and under which key to write the aggregate once encoded.
    pub cache: Option<(std::path::PathBuf, serde_json::Value)>,
    /// The extra episodes (crops dropped) and their tokens.
    pub extra: Option<(Collected, FrameBank)>,
}

/// The options of a collection with the seed, tasks and labelling of the
/// plan's expert episodes.
fn collect_options(plan: &TrainPlan) -> CollectOptions {
    let c = &plan.collect;
    CollectOptions {
        tasks: c.tasks.clone(),
        episodes: c.episodes,
        seed: plan.seed,
        max_steps: c.max_steps,
        perturb: c.perturb,
        teacher: c.teacher,
        vqa_frames: c.vqa_frames,
        ..Default::default()
    }
}

/// Builds the collection model. The vision tower is the first stage drawn
/// from the seeded generator, so this model and the trained one share its
/// frozen weights; a reused tower is loaded first, so that the aggregate
/// cache's key names it.
pub fn collector(plan: &TrainPlan) -> anyhow::Result<Collector> {
    let preset_tok =
        tokenizers::Tokenizer::from_bytes(PRESET_TOKENIZER).map_err(|e| anyhow::anyhow!("{e}"))?;
    let model = load_for_training(plan.model_config.clone(), preset_tok, &load_options(plan))?;
    if let Some(dir) = &plan.start.tower {
        let n = crate::train::pretrain::load_tower(&dir.join("model.safetensors"), &model)
            .with_context(|| format!("loading the tower of {}", dir.display()))?;
        tracing::info!(from = %dir.display(), tensors = n, "reusing a pre-trained tower");
    }
    Ok(Collector {
        model,
        copts: collect_options(plan),
    })
}

/// The seeded options every model of the run is built with.
pub fn load_options(plan: &TrainPlan) -> LoadOptions {
    LoadOptions {
        seed: plan.seed,
        ..Default::default()
    }
}

/// The collection stage: the aggregate from `--data-cache` or collected,
/// then the extra episodes.
pub fn gather(plan: &TrainPlan, c: &Collector, t_start: Instant) -> anyhow::Result<Gathered> {
    let cache = match &plan.data_cache {
        Some(dir) => Some((dir.clone(), aggregate_key(plan, c)?)),
        None => None,
    };
    let cached = match &cache {
        Some((dir, key)) => aggregate::load(dir, key, c.model.dtype())?,
        None => None,
    };
    let (data, val, cached_banks) = match cached {
        Some(agg) => {
            tracing::info!(dir = ?plan.data_cache, "loaded the cached aggregate and its tokens");
            (agg.data, agg.val, Some((agg.bank, agg.val_bank)))
        }
        None => {
            let (d, v) = collect_aggregate(plan, c)?;
            (d, v, None)
        }
    };
    tracing::info!(
        frames = data.labels.len(),
        track = data.track.len(),
        vqa = data.vqa.len(),
        val_track = val.track.len(),
        secs = t_start.elapsed().as_secs_f64(),
        "collected"
    );
    let extra = match &plan.extra {
        Some(e) => Some(extra_aggregate(plan, e, c)?),
        None => None,
    };
    Ok(Gathered {
        data,
        val,
        cached_banks,
        cache,
        extra,
    })
}

/// Collects the expert episodes, each DAgger checkpoint's episodes and the
/// held-out episodes.
fn collect_aggregate(plan: &TrainPlan, c: &Collector) -> anyhow::Result<(Collected, Collected)> {
    let vision = &plan.model_config.vision;
    let grid = plan.model_config.pooling.fine_grid;
    let copts = &c.copts;
    let bar = progress(copts.episodes * copts.tasks.len(), "collect", "episodes");
    let mut data = collect(vision, grid, copts, || bar.inc(1))?;
    bar.finish();
    for (k, dir) in plan.dagger.checkpoints.iter().enumerate() {
        data.append(dagger_drives(plan, &plan.dagger, k, dir, copts)?);
    }
    // Held-out episodes (another seed) for the offline check at the end.
    let vopts = CollectOptions {
        episodes: plan.collect.val_episodes,
        seed: plan.seed ^ 0x5A17_0000_0000,
        track_stride: 5,
        ..copts.clone()
    };
    let val = collect(vision, grid, &vopts, || {})?;
    Ok((data, val))
}

/// The `k`-th DAgger checkpoint `dir`'s episodes: driven by it (handing
/// blocks to the expert), or replayed from the drive cache when recorded
/// there from the same weights and options, and recorded there otherwise.
fn dagger_drives(
    plan: &TrainPlan,
    dagger: &DaggerPlan,
    k: usize,
    dir: &std::path::Path,
    copts: &CollectOptions,
) -> anyhow::Result<Collected> {
    let cfg = &plan.model_config;
    let student = Arc::new(load_model(&dir.to_string_lossy(), &LoadOptions::default())?);
    anyhow::ensure!(
        student.config.vision.image_size == cfg.vision.image_size,
        "--dagger {}: its frames are {} px, this config's {}",
        dir.display(),
        student.config.vision.image_size,
        cfg.vision.image_size
    );
    let mut dopts = CollectOptions {
        episodes: dagger.episodes,
        seed: plan.seed ^ 0xDA66_0000_0000 ^ ((k as u64) << 24),
        student: Some(Student {
            model: student,
            beta: dagger.beta,
            block: DAGGER_BLOCK,
        }),
        ..copts.clone()
    };
    let cache = match &dagger.drives {
        Some(root) => {
            let name = dir.file_name().map_or_else(
                || "checkpoint".to_string(),
                |n| n.to_string_lossy().into_owned(),
            );
            let key = drives::DriveKey {
                model_hash: drives::checkpoint_hash(dir)?,
                seed: dopts.seed,
                episodes: dopts.episodes,
                tasks: dopts.tasks.clone(),
                max_steps: dopts.max_steps,
                perturb: dopts.perturb,
                beta: dagger.beta,
                block: DAGGER_BLOCK,
            };
            Some((root.join(format!("{k}-{name}.safetensors")), key))
        }
        None => None,
    };
    if let Some((path, key)) = &cache {
        if let Some(d) = drives::load(path, key)? {
            tracing::info!(path = %path.display(), "replaying recorded drives");
            dopts.replay = Some(Arc::new(d));
        }
    }
    let replayed = dopts.replay.is_some();
    let bar = progress(dagger.episodes * dopts.tasks.len(), "dagger", "episodes");
    let d = collect(&cfg.vision, cfg.pooling.fine_grid, &dopts, || bar.inc(1))?;
    bar.finish();
    if let Some((path, key)) = cache.as_ref().filter(|_| !replayed) {
        drives::save(path, key, &d.drives)?;
        tracing::info!(path = %path.display(), "recorded the drives");
    }
    tracing::info!(
        replayed,
        from = %dir.display(),
        frames = d.crops.len(),
        track = d.track.len(),
        student_steps = d.student_steps,
        student_final_err_m = d.student_err_sum / d.student_steps.max(1) as f64,
        "DAgger episodes (the student's last waypoint vs the label's, on the steps it drove)"
    );
    Ok(d)
}

/// What the aggregate depends on besides the code (the key of
/// `--data-cache`): the collection options, each `--dagger` checkpoint's
/// weights and the frozen tower whose tokens are cached.
fn aggregate_key(plan: &TrainPlan, c: &Collector) -> anyhow::Result<serde_json::Value> {
    let dagger = plan
        .dagger
        .checkpoints
        .iter()
        .map(|d| {
            Ok(serde_json::json!({
                "name": d.file_name().map(|n| n.to_string_lossy().into_owned()),
                "hash": drives::checkpoint_hash(d)?,
            }))
        })
        .collect::<crate::error::Result<Vec<_>>>()?;
    let mut key = collection_key(plan, &c.copts, &c.model)?;
    key.extend([
        (
            "val_episodes".to_string(),
            serde_json::json!(plan.collect.val_episodes),
        ),
        ("dagger".to_string(), serde_json::json!(dagger)),
        (
            "dagger_episodes".to_string(),
            serde_json::json!(plan.dagger.episodes),
        ),
        (
            "dagger_beta".to_string(),
            serde_json::json!(plan.dagger.beta),
        ),
    ]);
    Ok(serde_json::Value::Object(key))
}

/// What one collection's samples and tokens depend on besides the code: its
/// options, the config's frame shapes and the frozen tower (the shared part of
/// the `--data-cache` and `--extra-cache` keys).
fn collection_key(
    plan: &TrainPlan,
    copts: &CollectOptions,
    tower: &TrackVla,
) -> anyhow::Result<serde_json::Map<String, serde_json::Value>> {
    let cfg = &plan.model_config;
    let key = serde_json::json!({
        "tower": tower_hash(tower)?,
        "vision": cfg.vision, "pooling": cfg.pooling, "history_frames": cfg.history_frames,
        "tasks": copts.tasks, "episodes": copts.episodes, "seed": copts.seed,
        "max_steps": copts.max_steps, "perturb": copts.perturb, "teacher": copts.teacher,
        "vqa_frames": copts.vqa_frames, "track_stride": copts.track_stride,
        "vqa_stride": copts.vqa_stride,
    });
    match key {
        serde_json::Value::Object(m) => Ok(m),
        _ => anyhow::bail!("a collection key is a JSON object"),
    }
}

/// The extra episodes (expert-driven, their own seed) and their tokens from
/// the collector's frozen tower (crops dropped): loaded from `--extra-cache`
/// when written there under the same options and tower, else collected,
/// encoded and written there.
fn extra_aggregate(
    plan: &TrainPlan,
    extra: &ExtraPlan,
    c: &Collector,
) -> anyhow::Result<(Collected, FrameBank)> {
    let eopts = CollectOptions {
        tasks: extra.tasks.clone(),
        episodes: extra.episodes,
        seed: plan.seed ^ 0xE47A_0000_0000,
        student: None,
        replay: None,
        ..c.copts.clone()
    };
    let mut key = collection_key(plan, &eopts, &c.model)?;
    key.insert("extra".to_string(), serde_json::Value::Bool(true));
    let key = serde_json::Value::Object(key);
    if let Some(dir) = &extra.cache {
        if let Some(agg) = aggregate::load(dir, &key, c.model.dtype())? {
            tracing::info!(dir = %dir.display(), "loaded the cached extra episodes");
            return Ok((agg.data, agg.bank));
        }
    }
    let bar = progress(eopts.episodes * eopts.tasks.len(), "extra", "episodes");
    let cfg = &plan.model_config;
    let mut data = collect(&cfg.vision, cfg.pooling.fine_grid, &eopts, || bar.inc(1))?;
    bar.finish();
    let bank = encode_frames(&c.model, &data.crops, 32)?;
    if let Some(dir) = &extra.cache {
        let empty = (Collected::default(), FrameBank::default());
        aggregate::save(dir, &key, (&data, &bank), (&empty.0, &empty.1))?;
        tracing::info!(dir = %dir.display(), "cached the extra episodes and their tokens");
    }
    data.crops = Vec::new();
    Ok((data, bank))
}

/// The frozen tower's content hash, which names the tokens a cache holds.
fn tower_hash(tower: &TrackVla) -> anyhow::Result<String> {
    let named: Vec<(String, candle_core::Tensor)> = crate::train::pretrain::tower_vars(tower)?
        .into_iter()
        .map(|(k, v)| (k, v.as_tensor().clone()))
        .collect();
    Ok(aggregate::tensors_hash(&named)?)
}
