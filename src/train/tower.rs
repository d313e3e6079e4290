//! `trackvla pretrain-tower`: re-trains the frozen vision tower of a
//! checkpoint on frames of many more simulator scenes than an LLM run
//! collects (every few steps of many expert episodes, with a brightness
//! augmentation), towards the same cell targets as `train::pretrain`, and
//! writes the checkpoint back with only the tower changed — for `trackvla
//! train --tower` (and `--init`). It reports the tower's held-out cell colour
//! accuracy and mean-token bearing R² before and after, on episodes of
//! another seed.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::Context;
use candle_core::DType;

use crate::config::TrackVlaConfig;
use crate::model::loader::{load_for_training, save_checkpoint, LoadOptions};
use crate::model::TrackVla;
use crate::progress::bar as progress;
use crate::train::data::{encode_frames, tower_frames, CollectOptions};
use crate::train::plot::plot_pretrain;
use crate::train::pretrain::{
    cell_colour_acc, load_vars, mean_tokens, nearest_r2, pretrain_tower, FrameLabels, NearestValue,
    PretrainOptions, TOWER_PREFIX,
};
use crate::train::run::StepLog;

/// `trackvla pretrain-tower` options.
#[derive(Debug, Clone, clap::Args)]
pub struct TowerArgs {
    /// Output checkpoint folder: `--init` with the re-trained tower.
    #[arg(long)]
    pub out: PathBuf,
    /// Checkpoint whose projector, LLM, head, anchors and tokenizer are kept
    /// and whose tower is continued.
    #[arg(long)]
    pub init: PathBuf,
    /// Start the tower from seeded random weights instead of `--init`'s.
    #[arg(long)]
    pub scratch: bool,
    /// Seed of the episodes (disjoint from `train`'s and the evaluation's),
    /// the batch draws and the augmentation.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Expert episodes per task (STT, DT, AT).
    #[arg(long, default_value_t = 100)]
    pub episodes: usize,
    /// Render and keep every N-th step of an episode.
    #[arg(long, default_value_t = 5)]
    pub stride: usize,
    /// Held-out episodes per task (another seed) for the checks.
    #[arg(long, default_value_t = 10)]
    pub val_episodes: usize,
    /// Optimiser steps (the cosine schedule spans them; `--minutes` may stop earlier).
    #[arg(long, default_value_t = 2000)]
    pub steps: usize,
    /// Frames per step.
    #[arg(long, default_value_t = 8)]
    pub batch: usize,
    #[arg(long, default_value_t = 1e-3)]
    pub lr: f64,
    /// Brightness gain drawn per frame from [1 − j, 1 + j] (0: none).
    #[arg(long, default_value_t = 0.25)]
    pub gain_jitter: f32,
    /// Wall-clock budget of the optimisation.
    #[arg(long, default_value_t = 30.0)]
    pub minutes: f64,
    /// Weight of the ln-depth channels' squared error against the other
    /// label channels' 1.
    #[arg(long, default_value_t = 1.0)]
    pub depth_weight: f32,
    /// Stop after this many steps, the schedule still spanning `--steps`:
    /// replays exactly a run that `--minutes` stopped.
    #[arg(long)]
    pub stop_after: Option<usize>,
    /// Step limit of an episode.
    #[arg(long, default_value_t = 300)]
    pub max_steps: usize,
    /// Largest heading perturbation (rad) of the executed expert plans.
    #[arg(long, default_value_t = 0.35)]
    pub perturb: f32,
}

/// Training frames the in-sample side of the bearing check is fitted on
/// (every k-th, so the check costs a fixed time).
const FIT_FRAMES: usize = 2000;

/// The tower checks of one model: held-out cell colour accuracy, the same on
/// training frames, and the nearest person's bearing R² from the mean fine
/// token (fitted on training frames, scored on held-out ones), and its ln
/// depth likewise.
fn tower_checks(
    model: &TrackVla,
    fit: (&[image::RgbImage], &[FrameLabels]),
    val: (&[image::RgbImage], &[FrameLabels]),
) -> anyhow::Result<serde_json::Value> {
    let fit_bank = encode_frames(model, fit.0, 32)?;
    let val_bank = encode_frames(model, val.0, 32)?;
    let colour = cell_colour_acc(&val_bank, val.1)?;
    let colour_fit = cell_colour_acc(&fit_bank, fit.1)?;
    let (tf, tv) = (mean_tokens(&fit_bank)?, mean_tokens(&val_bank)?);
    let r2 = nearest_r2((&tf, fit.1), (&tv, val.1), NearestValue::Bearing)?;
    let depth_r2 = nearest_r2((&tf, fit.1), (&tv, val.1), NearestValue::LnDepth)?;
    Ok(serde_json::json!({
        "mean_token_depth_r2": depth_r2,
        "held_out_cell_colour_acc": colour,
        "train_cell_colour_acc": colour_fit,
        "mean_token_bearing_r2": r2,
    }))
}

/// Runs `trackvla pretrain-tower`.
pub fn pretrain_tower_main(a: TowerArgs) -> anyhow::Result<()> {
    let t_start = Instant::now();
    let cfg = TrackVlaConfig::from_file(&a.init.join("config.json"))
        .with_context(|| format!("reading {}/config.json", a.init.display()))?;
    let tok_json = std::fs::read_to_string(a.init.join("tokenizer.json"))
        .with_context(|| format!("reading {}/tokenizer.json", a.init.display()))?;
    let tok = tokenizers::Tokenizer::from_bytes(tok_json.as_bytes())
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let opts = LoadOptions {
        seed: a.seed,
        ..Default::default()
    };
    let model = load_for_training(cfg.clone(), tok, &opts)?;
    let scratch = a.scratch;
    let keep = crate::train::vars_where(&model, |k| !(scratch && k.starts_with(TOWER_PREFIX)))?;
    let n = load_vars(&a.init.join("model.safetensors"), &keep, true)
        .with_context(|| format!("loading {}", a.init.display()))?;
    tracing::info!(from = %a.init.display(), tensors = n, scratch, "loaded the checkpoint");

    let grid = cfg.pooling.fine_grid;
    let copts = CollectOptions {
        episodes: a.episodes,
        seed: a.seed ^ 0x70E5_0000_0000,
        max_steps: a.max_steps,
        perturb: a.perturb,
        ..Default::default()
    };
    let bar = progress(a.episodes * copts.tasks.len(), "collect", "episodes");
    let (crops, labels) = tower_frames(&cfg.vision, grid, &copts, a.stride, || bar.inc(1))?;
    bar.finish();
    let vopts = CollectOptions {
        episodes: a.val_episodes,
        seed: a.seed ^ 0x70E5_5A17_0000,
        ..copts.clone()
    };
    let (vcrops, vlabels) = tower_frames(&cfg.vision, grid, &vopts, a.stride, || {})?;
    anyhow::ensure!(!crops.is_empty(), "no frames collected");
    tracing::info!(
        frames = crops.len(),
        val_frames = vcrops.len(),
        secs = t_start.elapsed().as_secs_f64(),
        "collected"
    );
    let every = crops.len().div_ceil(FIT_FRAMES).max(1);
    let fit_crops: Vec<image::RgbImage> = crops.iter().step_by(every).cloned().collect();
    let fit_labels: Vec<FrameLabels> = labels.iter().step_by(every).cloned().collect();
    let before = tower_checks(&model, (&fit_crops, &fit_labels), (&vcrops, &vlabels))?;
    tracing::info!(%before, "tower checks before");

    std::fs::create_dir_all(&a.out)?;
    let popts = PretrainOptions {
        steps: a.steps,
        batch: a.batch,
        lr: a.lr,
        seed: a.seed,
        gain_jitter: a.gain_jitter,
        stop_after: a.stop_after,
        depth_weight: a.depth_weight,
    };
    let mut log = StepLog::create(&a.out.join("pretrain_log.jsonl"), a.steps, "tower")?;
    let deadline = Instant::now() + Duration::from_secs_f64(a.minutes * 60.0);
    let rows = pretrain_tower(&model, &crops, &labels, &popts, Some(deadline), |r| {
        log.row(r.step, r, || {
            format!(
                "loss {:.4} (colour {:.4} acc {:.2} frame {:.4})",
                r.loss, r.colour, r.colour_acc, r.frame
            )
        })
    })?;
    log.finish()?;
    plot_pretrain(&rows, &a.out)?;
    let after = tower_checks(&model, (&fit_crops, &fit_labels), (&vcrops, &vlabels))?;
    tracing::info!(%after, "tower checks after");
    save_checkpoint(&model, tok_json.as_bytes(), &a.out, DType::F32)?;
    let meta = serde_json::json!({
        "init": a.init, "scratch": a.scratch, "seed": a.seed, "episodes_per_task": a.episodes,
        "stride": a.stride, "val_episodes_per_task": a.val_episodes, "frames": crops.len(),
        "val_frames": vcrops.len(), "steps": a.steps, "steps_run": rows.len(), "batch": a.batch,
        "lr": a.lr, "gain_jitter": a.gain_jitter, "stop_after": a.stop_after, "depth_weight": a.depth_weight, "before": before, "after": after,
        "minutes_total": t_start.elapsed().as_secs_f64() / 60.0,
    });
    std::fs::write(
        a.out.join("tower_meta.json"),
        serde_json::to_string_pretty(&meta)?,
    )?;
    eprintln!(
        "wrote {} ({} steps, {:.1} min): before {before}, after {after}",
        a.out.display(),
        rows.len(),
        t_start.elapsed().as_secs_f64() / 60.0
    );
    Ok(())
}
