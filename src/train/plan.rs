//! The checked plan of a `trackvla train` run: [`TrainArgs`]'s flags
//! resolved and validated once, before anything is collected. Every rule
//! that ties flags together lives in [`TrainPlan::new`]; the stages read the
//! plan, never the flags. The plan is written into `train_meta.json` under
//! `"plan"`.

use std::path::{Path, PathBuf};

use serde::Serialize;

use crate::config::TrackVlaConfig;
use crate::sim::episode::Task;
use crate::train::cli::TrainArgs;
use crate::train::data::Teacher;
use crate::train::TrainOptions;

/// A flag value or combination the run refuses, found before any work.
#[derive(Debug, thiserror::Error)]
pub enum PlanError {
    /// `flag` has an effect only together with `needs`.
    #[error("{flag} needs {needs}")]
    Needs {
        flag: &'static str,
        needs: &'static str,
    },
    /// `flag`'s value lies outside what it accepts.
    #[error("{flag} must be {expected}, got {got}")]
    OutOfRange {
        flag: &'static str,
        expected: &'static str,
        got: String,
    },
    /// A checkpoint folder named by `flag` lacks a file the run reads.
    #[error("{flag} {}: no {file} there", dir.display())]
    MissingFile {
        flag: &'static str,
        dir: PathBuf,
        file: &'static str,
    },
    /// `--config` is neither a preset nor a readable config.json.
    #[error("--config {name}: {source}")]
    Config {
        name: String,
        source: crate::error::Error,
    },
    /// The config trains no action head.
    #[error("--config {0}: the config has no action head")]
    NoActionHead(String),
    /// The plan cannot be written into train_meta.json (a path that is not UTF-8).
    #[error("the plan cannot be recorded in train_meta.json: {0}")]
    Unrecordable(String),
}

/// What the expert episodes are and how their samples are labelled.
#[derive(Debug, Clone, Serialize)]
pub struct CollectPlan {
    pub tasks: Vec<Task>,
    /// Expert episodes per task.
    pub episodes: usize,
    pub max_steps: usize,
    pub perturb: f32,
    pub teacher: Teacher,
    /// Frames each recognition question is asked over (at most the config's
    /// history window).
    pub vqa_frames: usize,
    /// Held-out expert episodes per task.
    pub val_episodes: usize,
}

/// DAgger: the checkpoints that drive episodes of their own (none: no
/// DAgger; the other values still key the aggregate cache).
#[derive(Debug, Clone, Serialize)]
pub struct DaggerPlan {
    pub checkpoints: Vec<PathBuf>,
    /// Episodes per task and checkpoint.
    pub episodes: usize,
    /// Probability that the expert drives a block.
    pub beta: f32,
    /// Drive cache folder.
    pub drives: Option<PathBuf>,
}

/// More expert episodes appended to the aggregate.
#[derive(Debug, Clone, Serialize)]
pub struct ExtraPlan {
    pub episodes: usize,
    pub tasks: Vec<Task>,
    pub cache: Option<PathBuf>,
}

/// What the trained model starts from.
#[derive(Debug, Clone, Serialize)]
pub struct StartPlan {
    /// Checkpoint whose projector, LLM, head and tokenizer are continued.
    pub init: Option<PathBuf>,
    /// Keep `init`'s anchors and trajectory normalisation.
    pub keep_anchors: bool,
    /// Checkpoint whose frozen vision tower is reused.
    pub tower: Option<PathBuf>,
}

/// Vision-tower pre-training (absent when a tower is reused or no steps are asked).
#[derive(Debug, Clone, Serialize)]
pub struct PretrainPlan {
    pub steps: usize,
    pub batch: usize,
    pub lr: f64,
    pub minutes: f64,
}

/// How the tracking samples are drawn.
#[derive(Debug, Clone, Serialize)]
pub struct DrawPlan {
    pub choice_repeat: usize,
    pub not_nearest_repeat: usize,
    pub far_repeat: usize,
    pub far_tail: f64,
}

/// The optimiser's run over projector, LLM and head.
#[derive(Debug, Clone, Serialize)]
pub struct FitPlan {
    pub steps: usize,
    pub stop_after: Option<usize>,
    pub batch: usize,
    pub vqa_batch: usize,
    pub lambda: f64,
    pub lr: f64,
    pub plan_probe: f64,
    pub target_probe: f64,
    pub target_depth_weight: f64,
    pub soft_anchors: f64,
    /// Seed of the batch draws and the diffusion noise.
    pub sample_seed: u64,
}

impl FitPlan {
    /// The optimiser's options.
    pub fn options(&self) -> TrainOptions {
        TrainOptions {
            steps: self.steps,
            batch_track: self.batch,
            batch_vqa: self.vqa_batch,
            lambda: self.lambda,
            lr: self.lr,
            warmup_steps: (self.steps / 30).max(10),
            seed: self.sample_seed,
            plan_probe: self.plan_probe,
            target_probe: self.target_probe,
            target_depth_weight: self.target_depth_weight,
            stop_after: self.stop_after,
            soft_anchor_temp: self.soft_anchors,
            ..Default::default()
        }
    }
}

/// The checks during the optimisation.
#[derive(Debug, Clone, Serialize)]
pub struct CheckPlan {
    /// Held-out check every N steps (0: only at the end).
    pub val_every: usize,
    /// Closed-loop episodes per task at every held-out check (0: none).
    pub loop_check: usize,
    pub loop_seed: u64,
}

/// A validated `trackvla train` run.
#[derive(Debug, Clone, Serialize)]
pub struct TrainPlan {
    pub out: PathBuf,
    pub seed: u64,
    /// Wall-clock budget of the whole run.
    pub minutes: f64,
    /// The preset or config.json named by `--config`.
    pub config: String,
    /// Its architecture (the vocabulary is replaced by the run).
    #[serde(skip)]
    pub model_config: TrackVlaConfig,
    pub collect: CollectPlan,
    pub dagger: DaggerPlan,
    pub extra: Option<ExtraPlan>,
    pub data_cache: Option<PathBuf>,
    pub start: StartPlan,
    pub pretrain: Option<PretrainPlan>,
    /// History window of the trained model (`None`: the config's).
    pub history_frames: Option<usize>,
    pub draw: DrawPlan,
    pub fit: FitPlan,
    pub checks: CheckPlan,
}

/// `Ok` when `ok`, else `flag`'s [`PlanError::OutOfRange`].
fn range(
    ok: bool,
    flag: &'static str,
    expected: &'static str,
    got: impl std::fmt::Display,
) -> Result<(), PlanError> {
    match ok {
        true => Ok(()),
        false => Err(PlanError::OutOfRange {
            flag,
            expected,
            got: got.to_string(),
        }),
    }
}

/// `Ok` unless `flag` is set without `needs`.
fn needs(set: bool, has: bool, flag: &'static str, other: &'static str) -> Result<(), PlanError> {
    match set && !has {
        true => Err(PlanError::Needs { flag, needs: other }),
        false => Ok(()),
    }
}

/// `Ok` when every file of `files` is in the checkpoint folder `dir`.
fn has_files(flag: &'static str, dir: &Path, files: &[&'static str]) -> Result<(), PlanError> {
    match files.iter().find(|f| !dir.join(f).is_file()) {
        Some(file) => Err(PlanError::MissingFile {
            flag,
            dir: dir.to_path_buf(),
            file,
        }),
        None => Ok(()),
    }
}

impl TrainPlan {
    /// Resolves and checks `a`: the cross-flag rules, the value ranges, the
    /// config and the checkpoint folders the run reads.
    pub fn new(a: TrainArgs) -> Result<Self, PlanError> {
        check_flags(&a)?;
        let model_config = match TrackVlaConfig::preset(&a.config) {
            Some(c) => c,
            None => TrackVlaConfig::from_file(Path::new(&a.config)).map_err(|source| {
                PlanError::Config {
                    name: a.config.clone(),
                    source,
                }
            })?,
        };
        if model_config.action_head.is_none() {
            return Err(PlanError::NoActionHead(a.config));
        }
        let plan = Self::resolve(a, model_config);
        plan.check_inputs()?;
        // Refused now rather than after the run, when train_meta.json is written.
        serde_json::to_value(&plan).map_err(|e| PlanError::Unrecordable(e.to_string()))?;
        Ok(plan)
    }

    /// The plan of checked flags.
    fn resolve(a: TrainArgs, model_config: TrackVlaConfig) -> Self {
        let collect = CollectPlan {
            vqa_frames: a.vqa_frames.min(model_config.history_frames),
            tasks: a.tasks,
            episodes: a.episodes,
            max_steps: a.max_steps,
            perturb: a.perturb,
            teacher: a.teacher,
            val_episodes: a.val_episodes,
        };
        let dagger = DaggerPlan {
            checkpoints: a.dagger,
            episodes: a.dagger_episodes,
            beta: a.dagger_beta,
            drives: a.drives,
        };
        let extra = (a.extra_episodes > 0).then_some(ExtraPlan {
            episodes: a.extra_episodes,
            tasks: a.extra_tasks,
            cache: a.extra_cache,
        });
        let pretrain = (a.tower.is_none() && a.pretrain_steps > 0).then_some(PretrainPlan {
            steps: a.pretrain_steps,
            batch: a.pretrain_batch,
            lr: a.pretrain_lr,
            minutes: a.pretrain_minutes,
        });
        let fit = FitPlan {
            steps: a.steps,
            stop_after: a.stop_after,
            batch: a.batch,
            vqa_batch: a.vqa_batch.unwrap_or(a.batch),
            lambda: a.lambda,
            lr: a.lr,
            plan_probe: a.plan_probe,
            target_probe: a.target_probe,
            target_depth_weight: a.target_depth_weight,
            soft_anchors: a.soft_anchors,
            sample_seed: a.sample_seed.unwrap_or(a.seed),
        };
        Self {
            out: a.out,
            seed: a.seed,
            minutes: a.minutes,
            config: a.config,
            model_config,
            collect,
            dagger,
            extra,
            data_cache: a.data_cache,
            start: StartPlan {
                init: a.init,
                keep_anchors: a.keep_anchors,
                tower: a.tower,
            },
            pretrain,
            history_frames: (a.history_frames > 0).then_some(a.history_frames),
            draw: DrawPlan {
                choice_repeat: a.choice_repeat,
                not_nearest_repeat: a.not_nearest_repeat,
                far_repeat: a.far_repeat,
                far_tail: a.far_tail,
            },
            fit,
            checks: CheckPlan {
                val_every: a.val_every,
                loop_check: a.loop_check,
                loop_seed: a.loop_seed,
            },
        }
    }

    /// The checkpoint folders the run reads hold the files it reads.
    fn check_inputs(&self) -> Result<(), PlanError> {
        const WEIGHTS: &str = "model.safetensors";
        if let Some(dir) = &self.start.init {
            has_files("--init", dir, &[WEIGHTS, "tokenizer.json"])?;
            if self.start.keep_anchors {
                has_files("--init", dir, &["config.json"])?;
            }
        }
        if let Some(dir) = &self.start.tower {
            has_files("--tower", dir, &[WEIGHTS])?;
        }
        // A DAgger checkpoint is loaded as any checkpoint folder is (sharded,
        // GGUF, LLaVA-style); only its drive and cache keys hash model.safetensors.
        let hashed = self.dagger.drives.is_some() || self.data_cache.is_some();
        for dir in &self.dagger.checkpoints {
            has_files("--dagger", dir, &["config.json"])?;
            if hashed {
                has_files("--dagger", dir, &[WEIGHTS])?;
            }
        }
        Ok(())
    }
}

/// The cross-flag rules and value ranges of `a`.
fn check_flags(a: &TrainArgs) -> Result<(), PlanError> {
    needs(a.keep_anchors, a.init.is_some(), "--keep-anchors", "--init")?;
    needs(
        a.data_cache.is_some(),
        a.tower.is_some(),
        "--data-cache",
        "--tower",
    )?;
    let extra = a.extra_episodes > 0;
    needs(extra, a.tower.is_some(), "--extra-episodes", "--tower")?;
    needs(
        a.extra_cache.is_some(),
        extra,
        "--extra-cache",
        "--extra-episodes > 0",
    )?;
    needs(
        a.drives.is_some(),
        !a.dagger.is_empty(),
        "--drives",
        "--dagger",
    )?;
    needs(
        a.loop_check > 0,
        a.val_every > 0,
        "--loop-check",
        "--val-every > 0",
    )?;
    let positive = |x: f64| x.is_finite() && x > 0.0;
    let non_negative = |x: f64| x.is_finite() && x >= 0.0;
    range(!a.tasks.is_empty(), "--tasks", "at least one task", "none")?;
    range(
        !extra || !a.extra_tasks.is_empty(),
        "--extra-tasks",
        "at least one task",
        "none",
    )?;
    range(a.batch > 0, "--batch", "at least 1", a.batch)?;
    range(a.max_steps > 0, "--max-steps", "at least 1", a.max_steps)?;
    range(a.vqa_frames > 0, "--vqa-frames", "at least 1", a.vqa_frames)?;
    range(positive(a.lr), "--lr", "a positive number", a.lr)?;
    range(
        positive(a.minutes),
        "--minutes",
        "a positive number",
        a.minutes,
    )?;
    for (flag, v) in [
        ("--lambda", a.lambda),
        ("--plan-probe", a.plan_probe),
        ("--target-probe", a.target_probe),
        ("--target-depth-weight", a.target_depth_weight),
    ] {
        range(non_negative(v), flag, "a number ≥ 0", v)?;
    }
    range(
        (0.0..=1.0).contains(&a.dagger_beta),
        "--dagger-beta",
        "in [0, 1]",
        a.dagger_beta,
    )?;
    range(
        a.dagger.is_empty() || a.dagger_episodes > 0,
        "--dagger-episodes",
        "at least 1 with --dagger",
        a.dagger_episodes,
    )?;
    range(
        a.far_repeat <= 1 || (a.far_tail > 0.0 && a.far_tail < 0.5),
        "--far-tail",
        "in (0, 0.5) with --far-repeat > 1",
        a.far_tail,
    )?;
    if a.tower.is_none() && a.pretrain_steps > 0 {
        range(
            a.pretrain_batch > 0,
            "--pretrain-batch",
            "at least 1",
            a.pretrain_batch,
        )?;
        range(
            positive(a.pretrain_lr),
            "--pretrain-lr",
            "a positive number",
            a.pretrain_lr,
        )?;
        range(
            positive(a.pretrain_minutes),
            "--pretrain-minutes",
            "a positive number",
            a.pretrain_minutes,
        )?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        args: TrainArgs,
    }

    fn plan(flags: &[&str]) -> Result<TrainPlan, PlanError> {
        let argv = ["train", "--out", "/tmp/unused"].iter().chain(flags);
        TrainPlan::new(Cli::try_parse_from(argv).expect("flags parse").args)
    }

    /// The defaults make a plan; the flags' values land in it.
    #[test]
    fn defaults_and_values_resolve() {
        let p = plan(&["--batch", "32", "--vqa-frames", "99"]).expect("plan");
        assert_eq!(p.fit.batch, 32);
        assert_eq!(p.fit.vqa_batch, 32, "--vqa-batch defaults to --batch");
        assert_eq!(
            p.fit.sample_seed, p.seed,
            "--sample-seed defaults to --seed"
        );
        assert_eq!(p.collect.vqa_frames, p.model_config.history_frames);
        assert!(p.pretrain.is_some() && p.dagger.checkpoints.is_empty() && p.extra.is_none());
        let json = serde_json::to_value(&p).expect("plan json");
        assert_eq!(json["fit"]["batch"], 32);
        assert!(json.get("model_config").is_none());
    }

    /// Each cross-flag rule is refused up front with the flags it names.
    #[test]
    fn cross_flag_rules_are_refused() {
        for (flags, says) in [
            (&["--keep-anchors"][..], "--keep-anchors needs --init"),
            (&["--data-cache", "/tmp/c"], "--data-cache needs --tower"),
            (&["--extra-episodes", "3"], "--extra-episodes needs --tower"),
            (&["--extra-cache", "/tmp/c"], "--extra-cache needs"),
            (&["--drives", "/tmp/d"], "--drives needs --dagger"),
            (
                &["--loop-check", "2", "--val-every", "0"],
                "--loop-check needs",
            ),
            (
                &["--far-repeat", "3", "--far-tail", "0.6"],
                "--far-tail must be",
            ),
            (&["--dagger-beta", "1.5"], "--dagger-beta must be"),
            (&["--lr", "0"], "--lr must be"),
            (&["--batch", "0"], "--batch must be"),
            (&["--config", "/nonexistent/config.json"], "--config"),
            (
                &["--tower", "/nonexistent/run"],
                "--tower /nonexistent/run: no model.safetensors",
            ),
        ] {
            let e = plan(flags).expect_err(says).to_string();
            assert!(e.contains(says), "{flags:?}: {e}");
        }
    }

    /// A reused tower skips pre-training; `--history-frames 0` keeps the config's.
    #[test]
    fn a_reused_tower_skips_pretraining() {
        let tower = concat!(env!("CARGO_MANIFEST_DIR"), "/weights/tiny");
        let p = plan(&["--tower", tower, "--history-frames", "0"]).expect("plan");
        assert!(p.pretrain.is_none());
        assert_eq!(p.history_frames, None);
    }
}
