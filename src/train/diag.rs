//! `trackvla train-diag`: the training recipe with measurements hooked in
//! that produce no better checkpoint: perfect tokens in place of the
//! tower's, the action head trained alone on the renderer's labels, the
//! ceilings of a perfect frame reader, and the read-out of the
//! instruction's target from the trained condition.

use std::ops::ControlFlow;

use crate::sim::episode::Task;
use crate::train::cli::TrainArgs;
use crate::train::data::{collect, encode_frames, CollectOptions};
use crate::train::plan::TrainPlan;
use crate::train::pretrain::{cell_targets, FrameLabels, TARGET_DIMS};
use crate::train::run::{run, Encoded, Probes, Trainee};
use crate::train::target::{readout_check, sample_label, Crowd, ReadoutCheck, TargetLabel};
use crate::train::{FrameBank, TrackItem};

/// Flags of `trackvla train-diag`: the recipe's, and the diagnostics.
#[derive(clap::Args, Debug, Clone)]
pub struct TrainDiagArgs {
    #[command(flatten)]
    pub train: TrainArgs,
    /// Replace every frame's tokens by the tower's pre-training targets
    /// computed from the renderer's labels (a perfect tower), to tell tower
    /// problems from LLM / head problems. The checkpoint is then useless on
    /// real frames.
    #[arg(long)]
    pub oracle_tokens: bool,
    /// Train only the action head for N steps on the renderer's labels of
    /// the nearest person as its condition, report the held-out check, and
    /// stop (no checkpoint is written).
    #[arg(long, default_value_t = 0)]
    pub head_probe: usize,
    /// Log how well ridge regressions from the renderer's labels of the
    /// nearest person predict the teacher's plan on the held-out episodes
    /// (last-waypoint error, plan value R²): what a perfect frame reader
    /// could reach.
    #[arg(long)]
    pub ceilings: bool,
    /// At the end, check how much of the instruction's target (seen,
    /// bearing, ln depth) the condition carries on the held-out episodes:
    /// ridge read-outs fitted on this many evenly spaced training samples
    /// (0: off); written to train_meta.json as `target_readout`. With
    /// `--stop-after 0` it checks the `--init` checkpoint as it is.
    #[arg(long, default_value_t = 0)]
    pub target_check: usize,
    /// With `--target-check`: score it on this many fresh DT episodes
    /// (expert-driven, a seed of their own, encoded by the tower) instead of
    /// the held-out episodes (0), for more frames where the target is not the
    /// nearest person.
    #[arg(long, default_value_t = 0)]
    pub check_episodes: usize,
}

/// The diagnostics of a `train-diag` run, hooked into the recipe.
#[derive(Debug, Clone, Copy)]
struct Diagnostics {
    oracle_tokens: bool,
    head_probe: usize,
    ceilings: bool,
    target_check: usize,
    check_episodes: usize,
}

impl Diagnostics {
    /// The diagnostics of `a`, checked against one another.
    fn new(a: &TrainDiagArgs) -> anyhow::Result<Self> {
        let d = Self {
            oracle_tokens: a.oracle_tokens,
            head_probe: a.head_probe,
            ceilings: a.ceilings,
            target_check: a.target_check,
            check_episodes: a.check_episodes,
        };
        anyhow::ensure!(
            d.oracle_tokens || d.head_probe > 0 || d.ceilings || d.target_check > 0,
            "train-diag needs a diagnostic: --oracle-tokens, --head-probe N, --ceilings or --target-check N"
        );
        anyhow::ensure!(
            d.check_episodes == 0 || d.target_check > 0,
            "--check-episodes needs --target-check"
        );
        anyhow::ensure!(
            d.head_probe == 0 || d.target_check == 0,
            "--head-probe stops before the training that --target-check reads"
        );
        Ok(d)
    }
}

/// Runs the recipe of `a.train` with `a`'s diagnostics.
pub fn train_diag_main(a: TrainDiagArgs) -> anyhow::Result<()> {
    let mut diag = Diagnostics::new(&a)?;
    let plan = TrainPlan::new(a.train)?;
    run(&plan, &mut diag)
}

impl Probes for Diagnostics {
    fn encoded(
        &mut self,
        plan: &TrainPlan,
        t: &Trainee,
        enc: &mut Encoded,
    ) -> anyhow::Result<ControlFlow<()>> {
        if self.oracle_tokens {
            let (c, fine, coarse) = (
                t.cfg.vision.hidden_size,
                t.cfg.pooling.fine_grid,
                t.cfg.pooling.coarse_grid,
            );
            let dev = t.model.device();
            oracle_tokens(&mut enc.bank, &enc.data.labels, c, fine, coarse, dev)?;
            oracle_tokens(&mut enc.val_bank, &enc.val.labels, c, fine, coarse, dev)?;
            tracing::warn!(
                "diagnostic run: the LLM sees the renderer's perfect tokens, not the tower's"
            );
        }
        if self.ceilings {
            ceilings(enc)?;
        }
        if self.head_probe > 0 {
            head_probe(plan, self.head_probe, t, enc)?;
            return Ok(ControlFlow::Break(()));
        }
        Ok(ControlFlow::Continue(()))
    }

    fn trained(
        &mut self,
        plan: &TrainPlan,
        t: &Trainee,
        enc: &Encoded,
    ) -> anyhow::Result<serde_json::Map<String, serde_json::Value>> {
        let mut out = serde_json::Map::new();
        if self.target_check > 0 {
            let r = target_check(plan, self.target_check, self.check_episodes, t, enc)?;
            out.insert("target_readout".to_string(), serde_json::to_value(r)?);
        }
        Ok(out)
    }
}

/// Overwrites the cached tokens of every frame with its [`cell_targets`]
/// (fine) and their average pooling (coarse).
fn oracle_tokens(
    bank: &mut FrameBank,
    labels: &[FrameLabels],
    c: usize,
    fine: usize,
    coarse: usize,
    dev: &candle_core::Device,
) -> anyhow::Result<()> {
    if labels.len() != bank.len() || c < TARGET_DIMS {
        anyhow::bail!(
            "oracle tokens need one label set per frame ({} for {}) and a tower of at least {TARGET_DIMS} channels ({c})",
            labels.len(),
            bank.len(),
        );
    }
    let k = fine / coarse.max(1);
    for (i, l) in labels.iter().enumerate() {
        let t = cell_targets(l, c);
        let f = candle_core::Tensor::from_vec(t, (coarse, k, coarse, k, c), dev)?;
        bank.coarse[i] = f.mean(3)?.mean(1)?.reshape((coarse * coarse, c))?;
        bank.fine[i] = f.reshape((fine * fine, c))?;
    }
    Ok(())
}

/// Logs the ridge ceilings of the renderer's labels: the last-waypoint
/// error from the current frame (and lags 3 and 10), and the plan values'
/// R² at waypoints 5 and 10.
fn ceilings(enc: &Encoded) -> anyhow::Result<()> {
    let train = (&enc.data.track[..], &enc.data.labels[..]);
    let held = (&enc.val.track[..], &enc.val.labels[..]);
    for wp in [2, 9] {
        for lags in [&[][..], &[3, 10]] {
            let (e, c) = crate::train::label_ridge_final_err(train, held, lags, wp)?;
            tracing::info!(
                wp,
                ?lags,
                ridge_err_m = e,
                const_err_m = c,
                "label ridge ceiling"
            );
        }
    }
    for wp in [4usize, 9] {
        let r2 = crate::train::label_ridge_r2(train, held, wp)?;
        tracing::info!(
            wp,
            x = r2[0],
            y = r2[1],
            theta = r2[2],
            "plan value R² from perfect labels"
        );
    }
    Ok(())
}

/// Trains the action head alone for `steps` steps on label features and
/// logs its held-out check.
fn head_probe(plan: &TrainPlan, steps: usize, t: &Trainee, enc: &Encoded) -> anyhow::Result<()> {
    let popts = crate::train::TrainOptions {
        steps,
        batch_track: plan.fit.batch,
        lambda: plan.fit.lambda,
        lr: plan.fit.lr,
        warmup_steps: (steps / 30).max(10),
        seed: plan.fit.sample_seed,
        ..Default::default()
    };
    let (side, err, cerr) = crate::train::head_probe(
        &t.model,
        (&enc.data.track, &enc.data.labels),
        (&enc.val.track, &enc.val.labels),
        &popts,
        |s, mse, bce| {
            if s % 100 == 0 {
                tracing::info!(step = s, mse, bce, "head probe");
            }
        },
    )?;
    tracing::info!(
        side,
        err,
        cerr,
        "head probe on label features (side acc, error m, constant m)"
    );
    Ok(())
}

/// The target read-out check: ridge read-outs fitted on `n` evenly spaced
/// training samples' conditions, scored on the held-out episodes or on
/// `episodes` fresh DT episodes.
fn target_check(
    plan: &TrainPlan,
    n: usize,
    episodes: usize,
    t: &Trainee,
    enc: &Encoded,
) -> anyhow::Result<ReadoutCheck> {
    let len = enc.data.track.len();
    let m = n.min(len);
    let idx: Vec<usize> = (0..m).map(|i| i * len / m.max(1)).collect();
    let fit = labelled(&enc.data.track, &enc.data.labels, &idx);
    let fresh = match episodes {
        0 => None,
        e => Some(fresh_episodes(plan, e, t)?),
    };
    let (held_set, held_bank) = match &fresh {
        Some((c, b)) => (c, b),
        None => (&enc.val, &enc.val_bank),
    };
    let all: Vec<usize> = (0..held_set.track.len()).collect();
    let held = labelled(&held_set.track, &held_set.labels, &all);
    let r = readout_check(&t.model, (&enc.bank, fit), (held_bank, held))?;
    eprintln!(
        "target read-out (fit {} / held-out {}): bearing R² {:.3}, MAE {:.3} (constant {:.3}); crowded ({}) MAE {:.3} (constant {:.3}); target not the nearest ({}): {:.3} from it, {:.3} from the nearest (the tower's reading, {}: {:.3} / {:.3}); seen acc {:.3} (majority {:.3}); ln depth R² {:.3}, MAE {:.3} (constant {:.3}; the tower's reading, {}: R² {:.3}, MAE {:.3}, constant {:.3})",
        r.fit_samples, r.held_out_samples, r.bearing_r2, r.bearing_mae, r.const_bearing_mae,
        r.crowded_samples, r.crowded_bearing_mae, r.crowded_const_bearing_mae,
        r.not_nearest_samples, r.not_nearest_to_target_mae, r.not_nearest_to_nearest_mae,
        r.tower_samples, r.tower_to_target_mae, r.tower_to_nearest_mae, r.seen_acc, r.majority_seen_acc,
        r.depth_r2, r.depth_mae, r.const_depth_mae, r.tower_depth_samples, r.tower_depth_r2,
        r.tower_depth_mae, r.tower_const_depth_mae
    );
    Ok(r)
}

/// The samples `idx` of `track` with their target labels.
fn labelled<'a>(
    track: &'a [TrackItem],
    labels: &[FrameLabels],
    idx: &[usize],
) -> Vec<(&'a TrackItem, TargetLabel, Crowd)> {
    idx.iter()
        .map(|&i| {
            let (l, c) = sample_label(&track[i], labels);
            (&track[i], l, c)
        })
        .collect()
}

/// `episodes` fresh expert-driven DT episodes (a seed of their own) and
/// their tokens.
fn fresh_episodes(
    plan: &TrainPlan,
    episodes: usize,
    t: &Trainee,
) -> anyhow::Result<(crate::train::data::Collected, FrameBank)> {
    let c = &plan.collect;
    let copts = CollectOptions {
        tasks: vec![Task::Dt],
        episodes,
        seed: plan.seed ^ 0xC4EC_0000_0000,
        max_steps: c.max_steps,
        perturb: c.perturb,
        teacher: c.teacher,
        track_stride: 5,
        vqa_frames: c.vqa_frames,
        ..Default::default()
    };
    let cfg = &plan.model_config;
    let data = collect(&cfg.vision, cfg.pooling.fine_grid, &copts, || {})?;
    let bank = encode_frames(&t.model, &data.crops, 32)?;
    Ok((data, bank))
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        args: TrainDiagArgs,
    }

    fn diag(flags: &[&str]) -> anyhow::Result<Diagnostics> {
        let argv = ["train-diag", "--out", "/tmp/unused"].iter().chain(flags);
        Diagnostics::new(&Cli::try_parse_from(argv)?.args)
    }

    /// A diagnostic is required, and the ones that cannot run together are refused.
    #[test]
    fn diagnostics_are_checked_against_one_another() {
        assert!(diag(&[]).is_err());
        assert!(diag(&["--check-episodes", "3"]).is_err());
        assert!(diag(&["--head-probe", "10", "--target-check", "5"]).is_err());
        let d = diag(&["--oracle-tokens", "--head-probe", "10", "--ceilings"]).expect("diag");
        assert!(d.oracle_tokens && d.ceilings && d.head_probe == 10);
        assert!(diag(&[
            "--target-check",
            "5",
            "--check-episodes",
            "2",
            "--steps",
            "3"
        ])
        .is_ok());
    }
}
