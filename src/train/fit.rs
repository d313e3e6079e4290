//! The optimisation stage of `trackvla train`: how the tracking samples are
//! drawn, the optimiser's run with its held-out and closed-loop checks, and
//! the saved checkpoint.

use std::io::Write;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use candle_core::DType;

use crate::model::loader::save_checkpoint;
use crate::train::plan::TrainPlan;
use crate::train::run::{Encoded, StepLog, Trainee};
use crate::train::target::{not_nearest, sample_label, TargetLabel};
use crate::train::{plot::plot_rows, report, validate, LogRow, TrackItem, Validation};

/// The tracking samples as the optimiser draws them (each repeated as the
/// plan's draw asks), with their target labels and the counts behind them.
pub struct Draw {
    pub drawn: Vec<TrackItem>,
    /// One target label per drawn sample.
    pub targets: Vec<TargetLabel>,
    /// Samples whose current frame shows two or more people.
    pub crowded: usize,
    /// Samples whose target is not the nearest of two or more people.
    pub not_nearest: usize,
    /// Bounds of the plan extent's tails (with `--far-repeat` > 1).
    pub tails: Option<(f32, f32)>,
    /// Samples whose plan extent lies in those tails.
    pub far: usize,
}

/// Draws the tracking samples: the crowded ones `--choice-repeat` times, then
/// those whose target is not the nearest `--not-nearest-repeat` times and
/// those in the plan extent's tails `--far-repeat` times on top.
pub fn draw(plan: &TrainPlan, data: &crate::train::data::Collected) -> anyhow::Result<Draw> {
    let d = &plan.draw;
    let (choice, crowded) =
        crate::train::repeat_choice_samples(&data.track, &data.labels, d.choice_repeat);
    tracing::info!(
        crowded,
        of = data.track.len(),
        repeat = d.choice_repeat,
        drawn_from = choice.len(),
        "tracking samples with two or more people in view (--choice-repeat)"
    );
    let tails = match d.far_repeat > 1 {
        true => Some(
            crate::train::plan_extent_tails(&data.track, d.far_tail)
                .ok_or_else(|| anyhow::anyhow!("--far-repeat needs an aggregate with plans"))?,
        ),
        false => None,
    };
    let mut out = Draw {
        drawn: Vec::new(),
        targets: Vec::new(),
        crowded,
        not_nearest: 0,
        tails,
        far: 0,
    };
    for t in choice {
        let (l, c) = sample_label(&t, &data.labels);
        let other = not_nearest(l, c);
        out.not_nearest += usize::from(other);
        let tail = tails.is_some_and(|b| crate::train::in_extent_tails(&t, b));
        out.far += usize::from(tail);
        let n = match other {
            true => d.not_nearest_repeat.max(1),
            false => 1,
        } * match tail {
            true => d.far_repeat,
            false => 1,
        };
        for _ in 0..n {
            out.drawn.push(t.clone());
            out.targets.push(l);
        }
    }
    log_draw(plan, &out);
    Ok(out)
}

/// Logs the counts of a [`Draw`].
fn log_draw(plan: &TrainPlan, d: &Draw) {
    tracing::info!(
        not_nearest = d.not_nearest,
        repeat = plan.draw.not_nearest_repeat,
        drawn_from = d.drawn.len(),
        "tracking samples whose target is not the nearest of two or more people (--not-nearest-repeat)"
    );
    if let Some((lo, hi)) = d.tails {
        tracing::info!(
            far = d.far,
            lo,
            hi,
            repeat = plan.draw.far_repeat,
            "tracking samples whose plan's forward extent is in its tails (--far-repeat)"
        );
    }
    if plan.fit.target_probe > 0.0 {
        let count = |f: fn(&TargetLabel) -> bool| d.targets.iter().filter(|t| f(t)).count();
        tracing::info!(
            seen = count(|t| matches!(t, TargetLabel::Seen { .. })),
            unseen = count(|t| *t == TargetLabel::Unseen),
            unknown = count(|t| *t == TargetLabel::Unknown),
            "target read-out labels (--target-probe)"
        );
    }
}

/// The checks during the optimisation: the held-out check (`val_log.jsonl`)
/// and the closed-loop check, whose checkpoint is written to `OUT/check`,
/// driven through the episodes (`loop_log.jsonl`) and copied to `OUT/best`
/// when its mean TR is the best so far.
pub struct Checks {
    out: PathBuf,
    val_every: usize,
    loop_check: usize,
    loop_seed: u64,
    val_log: std::fs::File,
    loop_log: std::fs::File,
    best_tr: f32,
}

impl Checks {
    /// Opens the checks' logs in the output folder.
    pub fn new(plan: &TrainPlan) -> anyhow::Result<Self> {
        Ok(Self {
            out: plan.out.clone(),
            val_every: plan.checks.val_every,
            loop_check: plan.checks.loop_check,
            loop_seed: plan.checks.loop_seed,
            val_log: std::fs::File::create(plan.out.join("val_log.jsonl"))?,
            loop_log: std::fs::File::create(plan.out.join("loop_log.jsonl"))?,
            best_tr: f32::NEG_INFINITY,
        })
    }

    /// The held-out check at `step` (none with `--val-every 0`); a failure is
    /// logged, not fatal.
    pub fn validate(&mut self, step: usize, t: &Trainee, enc: &Encoded) -> anyhow::Result<()> {
        if self.val_every == 0 {
            return Ok(());
        }
        match validate(&t.model, &enc.val_bank, &enc.val.track, 16) {
            Ok(v) => {
                if let Err(e) = self.log_validation(step, &v) {
                    tracing::warn!("writing val_log.jsonl failed: {e}");
                }
            }
            Err(e) => tracing::warn!("validation failed: {e}"),
        }
        Ok(())
    }

    fn log_validation(&mut self, step: usize, v: &Validation) -> anyhow::Result<()> {
        tracing::info!(
            step,
            anchor_acc = v.anchor_acc,
            final_err_m = v.final_err_m,
            const_err_m = v.const_final_err_m,
            positive_err_m = v.positive_final_err_m,
            side_acc = v.side_acc,
            cond_r2 = v.cond_r2_lateral,
            heading_err = v.heading_err_rad,
            const_heading_err = v.const_heading_err_rad,
            cond_r2_heading = v.cond_r2_heading,
            "held-out"
        );
        let row = serde_json::json!({"step": step, "validation": v});
        writeln!(self.val_log, "{row}")?;
        self.val_log.flush()?;
        Ok(())
    }

    /// The checks due after `steps` steps: the held-out check and the
    /// closed-loop check, every `--val-every` steps.
    fn after(&mut self, steps: usize, t: &Trainee, enc: &Encoded) -> anyhow::Result<()> {
        if self.val_every == 0 || !steps.is_multiple_of(self.val_every) {
            return Ok(());
        }
        self.validate(steps, t, enc)?;
        self.closed_loop(steps, t);
        Ok(())
    }

    /// The closed-loop check of the model after `step` steps (with
    /// `--loop-check`); a failure is logged, not fatal.
    fn closed_loop(&mut self, step: usize, t: &Trainee) {
        if self.loop_check == 0 {
            return;
        }
        if let Err(e) = self.try_closed_loop(step, t) {
            tracing::warn!("closed-loop check failed: {e}");
        }
    }

    fn try_closed_loop(&mut self, step: usize, t: &Trainee) -> anyhow::Result<()> {
        let check = self.out.join("check");
        save_checkpoint(&t.model, t.tok_json.as_bytes(), &check, DType::F32)?;
        let started = Instant::now();
        let res = report::closed_loop_check(&check, self.loop_check, self.loop_seed)?;
        let tr = res.iter().map(|r| r.2).sum::<f32>() / res.len().max(1) as f32;
        let tasks: Vec<_> = res
            .iter()
            .map(|(t, sr, tr)| serde_json::json!({"task": t.name(), "sr": sr, "tr": tr}))
            .collect();
        let row = serde_json::json!({
            "step": step,
            "episodes_per_task": self.loop_check,
            "seed": self.loop_seed,
            "tasks": tasks,
            "mean_tr": tr,
            "secs": started.elapsed().as_secs_f64(),
        });
        writeln!(self.loop_log, "{row}")?;
        self.loop_log.flush()?;
        tracing::info!(step, mean_tr = tr, ?res, "closed-loop check");
        if tr > self.best_tr {
            self.best_tr = tr;
            let best = self.out.join("best");
            std::fs::create_dir_all(&best)?;
            for f in ["config.json", "model.safetensors", "tokenizer.json"] {
                std::fs::copy(check.join(f), best.join(f))?;
            }
            std::fs::write(best.join("step.txt"), format!("{step}\n"))?;
        }
        Ok(())
    }
}

/// The optimiser's run over the drawn samples, until `--steps`,
/// `--stop-after` or the `--minutes` budget from `t_start`; every step is
/// logged to `train_log.jsonl` (flushed, so a stopped run keeps its log).
pub fn fit(
    plan: &TrainPlan,
    t: &Trainee,
    enc: &Encoded,
    draw: &Draw,
    checks: &mut Checks,
    t_start: Instant,
) -> anyhow::Result<Vec<LogRow>> {
    let topts = plan.fit.options();
    let mut log = StepLog::create(&plan.out.join("train_log.jsonl"), topts.steps, "train")?;
    let deadline = t_start + Duration::from_secs_f64(plan.minutes * 60.0);
    let rows = crate::train::train_targeted(
        &t.model,
        &enc.bank,
        &draw.drawn,
        &draw.targets,
        &enc.data.vqa,
        &topts,
        Some(deadline),
        |r| {
            log.row(r.step, r, || {
                format!(
                    "loss {:.3} (mse {:.4} bce {:.4} text {:.3} probe {:.4} target {:.3})",
                    r.loss, r.mse, r.bce, r.text, r.probe, r.target
                )
            });
            if let Err(e) = checks.after(r.step + 1, t, enc) {
                tracing::warn!("writing the held-out check failed: {e}");
            }
        },
    )?;
    log.finish()?;
    Ok(rows)
}

/// The save stage: the checkpoint in the output folder, a last closed-loop
/// check when the run stopped between checks, and `loss.png`.
pub fn save(
    plan: &TrainPlan,
    t: &Trainee,
    rows: &[LogRow],
    checks: &mut Checks,
) -> anyhow::Result<()> {
    save_checkpoint(&t.model, t.tok_json.as_bytes(), &plan.out, DType::F32)?;
    if checks.val_every > 0 && !rows.len().is_multiple_of(checks.val_every) {
        checks.closed_loop(rows.len(), t);
    }
    // loss.png: total, MSE, BCE, text.
    plot_rows(
        rows,
        [|r| r.loss, |r| r.mse, |r| r.bce, |r| r.text],
        &plan.out.join("loss.png"),
    )?;
    Ok(())
}
