//! The evaluation stage of `trackvla train` and its record: how much the
//! frozen tower's tokens tell, the final held-out check and recognition
//! accuracy, the closed-loop check, and `train_meta.json`.

use std::time::Instant;

use crate::config::TrackVlaConfig;
use crate::model::loader::{load_model, LoadOptions};
use crate::model::TrackVla;
use crate::sim::episode::Task;
use crate::train::fit::Draw;
use crate::train::plan::TrainPlan;
use crate::train::pretrain::{
    cell_colour_acc, mean_tokens, nearest_r2, perfect_mean_tokens, NearestValue, PretrainRow,
};
use crate::train::run::Encoded;
use crate::train::{validate, vqa_accuracy, LogRow, Validation, VqaAccuracy};

/// How much of the nearest person the frozen tower's mean fine token tells
/// (R², held-out unless named otherwise) and a perfect tower's, and the
/// tower's held-out cell colour accuracy.
#[derive(Debug, Clone, Copy)]
pub struct TowerReport {
    pub bearing_r2: f64,
    pub bearing_r2_in_sample: f64,
    pub perfect_bearing_r2: f64,
    pub depth_r2: f64,
    pub perfect_depth_r2: f64,
    pub colour_acc: f64,
}

/// Measures the [`TowerReport`] of the encoded aggregate.
pub fn tower_report(cfg: &TrackVlaConfig, enc: &Encoded) -> anyhow::Result<TowerReport> {
    use NearestValue::{Bearing, LnDepth};
    let c = cfg.vision.hidden_size;
    let (data, val) = (&enc.data.labels[..], &enc.val.labels[..]);
    let (fit, held) = (mean_tokens(&enc.bank)?, mean_tokens(&enc.val_bank)?);
    let (pfit, pheld) = (perfect_mean_tokens(data, c), perfect_mean_tokens(val, c));
    let (f, h) = ((&fit[..], data), (&held[..], val));
    let (pf, ph) = ((&pfit[..], data), (&pheld[..], val));
    let r = TowerReport {
        bearing_r2: nearest_r2(f, h, Bearing)?,
        bearing_r2_in_sample: nearest_r2(f, f, Bearing)?,
        perfect_bearing_r2: nearest_r2(pf, ph, Bearing)?,
        depth_r2: nearest_r2(f, h, LnDepth)?,
        perfect_depth_r2: nearest_r2(pf, ph, LnDepth)?,
        colour_acc: cell_colour_acc(&enc.val_bank, val)?,
    };
    tracing::info!(
        depth_r2 = r.depth_r2,
        depth_r2_ceiling = r.perfect_depth_r2,
        "nearest person's ln depth from the mean fine token (R² held-out, perfect tower)"
    );
    tracing::info!(
        colour_acc = r.colour_acc,
        "held-out cell colour accuracy of the tower"
    );
    tracing::info!(
        r2 = r.bearing_r2,
        r2_fit = r.bearing_r2_in_sample,
        r2_ceiling = r.perfect_bearing_r2,
        "nearest person's bearing from the mean fine token (R² held-out, in-sample)"
    );
    Ok(r)
}

/// The trained model's final held-out check and recognition accuracy.
pub struct Evaluation {
    pub validation: Validation,
    pub vqa: VqaAccuracy,
}

/// The evaluation stage: the held-out check and the recognition accuracy
/// of the trained model.
pub fn evaluate(model: &TrackVla, enc: &Encoded) -> anyhow::Result<Evaluation> {
    let v = validate(model, &enc.val_bank, &enc.val.track, 16)?;
    eprintln!(
        "held-out: {} samples, anchor acc {:.3}, final-waypoint error {:.3} m (constant plan {:.3} m), side acc {:.3}",
        v.samples, v.anchor_acc, v.final_err_m, v.const_final_err_m, v.side_acc
    );
    let vqa = vqa_accuracy(model, &enc.val_bank, &enc.val.vqa)?;
    eprintln!("held-out VQA: {vqa}");
    Ok(Evaluation { validation: v, vqa })
}

/// Closed-loop check of the checkpoint in `dir`: `episodes` STT and DT
/// episodes of `seed`, driven by the model as `trackvla eval` drives it.
/// Returns (task, SR, TR) per task.
pub fn closed_loop_check(
    dir: &std::path::Path,
    episodes: usize,
    seed: u64,
) -> anyhow::Result<Vec<(Task, f32, f32)>> {
    use crate::sim::eval::{evaluate, Batch, RunOptions};
    use crate::sim::policy::{ModelPolicy, Policy};
    let model = std::sync::Arc::new(load_model(&dir.to_string_lossy(), &LoadOptions::default())?);
    let make = || -> Result<Box<dyn Policy>, crate::sim::SimError> {
        Ok(Box::new(ModelPolicy::new(model.clone())))
    };
    let mut out = Vec::new();
    for task in [Task::Stt, Task::Dt] {
        let batch = Batch {
            task,
            episodes,
            seed,
            cfg: crate::sim::episode::SimConfig::default(),
            opts: RunOptions::default(),
            jobs: 2,
        };
        let r = evaluate(&batch, &make, &|_| Ok(()))?;
        let m: Vec<_> = r.iter().map(|r| r.metrics).collect();
        let s = crate::sim::metrics::Summary::of(&m);
        out.push((task, s.sr, s.tr));
    }
    Ok(out)
}

/// What `train_meta.json` records of a run.
pub struct Record<'a> {
    pub plan: &'a TrainPlan,
    pub enc: &'a Encoded,
    pub eval: &'a Evaluation,
    pub tower: &'a TowerReport,
    pub pre_rows: &'a [PretrainRow],
    pub rows: &'a [LogRow],
    pub draw: &'a Draw,
    pub t_start: Instant,
}

/// Writes `train_meta.json` (the plan, the evaluation, the counts, and
/// `extra`'s entries) and reports the run's end.
pub fn write_meta(
    r: &Record,
    extra: serde_json::Map<String, serde_json::Value>,
) -> anyhow::Result<()> {
    let (plan, enc, draw) = (r.plan, r.enc, r.draw);
    let pre_tail = &r.pre_rows[r.pre_rows.len().saturating_sub(50)..];
    let tail_mean = |f: fn(&PretrainRow) -> f32| {
        pre_tail.iter().map(f).sum::<f32>() / pre_tail.len().max(1) as f32
    };
    let t = r.tower;
    let minutes = r.t_start.elapsed().as_secs_f64() / 60.0;
    // Paths that are not UTF-8 make this an error, not a panic in `json!`.
    let plan_json = serde_json::to_value(plan)?;
    let mut meta = serde_json::json!({
        "plan": plan_json,
        "validation": r.eval.validation,
        "vqa": r.eval.vqa,
        "pretrain": {
            "steps_run": r.pre_rows.len(),
            "batch": plan.pretrain.as_ref().map(|p| p.batch),
            "lr": plan.pretrain.as_ref().map(|p| p.lr),
            "last50_loss": tail_mean(|r| r.loss), "last50_colour_acc": tail_mean(|r| r.colour_acc),
            "mean_token_bearing_r2": t.bearing_r2, "mean_token_bearing_r2_in_sample": t.bearing_r2_in_sample,
            "target_bearing_r2": t.perfect_bearing_r2, "held_out_cell_colour_acc": t.colour_acc,
            "mean_token_depth_r2": t.depth_r2, "target_depth_r2": t.perfect_depth_r2,
        },
        "seed": plan.seed, "episodes_per_task": plan.collect.episodes,
        "max_steps": plan.collect.max_steps, "perturb": plan.collect.perturb,
        "frames": enc.bank.len(), "val_samples": enc.val.track.len(),
        "track_samples": enc.data.track.len(), "vqa_samples": enc.data.vqa.len(),
        "steps_run": r.rows.len(), "options": plan.fit.options(),
        "choice_repeat": plan.draw.choice_repeat, "crowded_track_samples": draw.crowded,
        "not_nearest_repeat": plan.draw.not_nearest_repeat, "not_nearest_track_samples": draw.not_nearest,
        "far_repeat": plan.draw.far_repeat, "far_tail": plan.draw.far_tail,
        "far_tails": draw.tails, "far_track_samples": draw.far,
        "minutes_total": minutes,
    });
    if let Some(m) = meta.as_object_mut() {
        m.extend(extra);
    }
    std::fs::write(
        plan.out.join("train_meta.json"),
        serde_json::to_string_pretty(&meta)?,
    )?;
    eprintln!(
        "wrote {} ({} steps, {minutes:.1} min)",
        plan.out.display(),
        r.rows.len(),
    );
    Ok(())
}
