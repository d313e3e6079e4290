//! `trackvla train`: collect simulator data with the frozen vision tower,
//! build the word tokenizer, fit anchors and normalisation, train the
//! projector + LLM + action head, and write a checkpoint folder with a loss log
//! and loss-curve PNG.

use std::io::Write;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::Context;
use candle_core::DType;

use crate::config::TrackVlaConfig;
use crate::model::loader::{load_for_training, LoadOptions, PRESET_TOKENIZER};
use crate::progress::bar as progress;
use crate::sim::episode::Task;
use crate::sim::people::NamedColor;
use crate::train::data::{collect, encode_frames, CollectOptions, Student, Teacher};
use crate::train::pretrain::{cell_targets, copy_tower, pretrain_tower, PretrainOptions};
use crate::train::{kmeans, load_anchors, set_anchors, validate, vocab, FrameBank, TrainOptions};

/// Flags of `trackvla train`.
#[derive(clap::Args, Debug, Clone)]
pub struct TrainArgs {
    /// Output checkpoint folder.
    #[arg(long)]
    pub out: PathBuf,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Seed of the optimisers' batch draws and diffusion noise (the LLM
    /// training's and `--head-probe`'s; default: `--seed`). A run continued (`--init`) on the same aggregate as its
    /// predecessor sets another, so that it does not redraw the batches the
    /// predecessor drew; `--seed` still fixes the episodes (and the drive cache).
    #[arg(long)]
    pub sample_seed: Option<u64>,
    /// Wall-clock budget of the whole run (collection + optimisation); the
    /// optimiser stops early when it is reached.
    #[arg(long, default_value_t = 55.0)]
    pub minutes: f64,
    /// Preset or config.json whose architecture is trained (vocabulary replaced).
    #[arg(long, default_value = "tiny")]
    pub config: String,
    /// Tasks whose expert episodes are collected (comma-separated).
    #[arg(long, value_enum, value_delimiter = ',', default_values_t = [Task::Stt, Task::Dt, Task::At])]
    pub tasks: Vec<Task>,
    /// Expert episodes per task (STT, DT, AT).
    #[arg(long, default_value_t = 60)]
    pub episodes: usize,
    /// Step limit of a collected episode.
    #[arg(long, default_value_t = 300)]
    pub max_steps: usize,
    /// Optimiser steps (the cosine schedule spans them; `--minutes` may stop earlier).
    #[arg(long, default_value_t = 3000)]
    pub steps: usize,
    /// Frames each recognition question is asked over: the last N up to the
    /// current one, as a session's VQA sees its history (1: the current frame
    /// only, as the runs behind weights/tiny were trained).
    #[arg(long, default_value_t = 32)]
    pub vqa_frames: usize,
    /// History window of the trained model (frames before the current one;
    /// 0: the config's, 32 for the tiny preset): tracking samples and
    /// recognition questions are fed over the last N frames, and the saved
    /// config serves with N. Applied after the collection, so `--data-cache`
    /// and `--extra-cache` still hit. Fewer history tokens make a step
    /// cheaper; k2's DT row over 1 or 8 frames is within noise of its row
    /// over 32 (sessions 31–32).
    #[arg(long, default_value_t = 0)]
    pub history_frames: usize,
    /// Stop after this many optimiser steps, the schedule still spanning
    /// `--steps`: replays exactly a run that `--minutes` stopped early.
    #[arg(long)]
    pub stop_after: Option<usize>,
    /// Tracking samples per step (as many VQA samples: 1:1).
    #[arg(long, default_value_t = 8)]
    pub batch: usize,
    /// λ, the weight of the anchor classification loss (SPEC §1: 100; other
    /// values are for diagnostics).
    #[arg(long, default_value_t = 100.0)]
    pub lambda: f64,
    /// VQA samples per step (default: as many as `--batch`, the 1:1;
    /// other values are for diagnostics).
    #[arg(long)]
    pub vqa_batch: Option<usize>,
    #[arg(long, default_value_t = 1e-3)]
    pub lr: f64,
    /// Largest heading perturbation (rad) of the executed expert plans.
    #[arg(long, default_value_t = 0.35)]
    pub perturb: f32,
    /// Vision-tower pre-training steps (0: keep the random tower).
    #[arg(long, default_value_t = 1500)]
    pub pretrain_steps: usize,
    /// Frames per pre-training step.
    #[arg(long, default_value_t = 16)]
    pub pretrain_batch: usize,
    #[arg(long, default_value_t = 1e-3)]
    pub pretrain_lr: f64,
    /// Wall-clock budget of pre-training (its own deadline inside `--minutes`).
    #[arg(long, default_value_t = 15.0)]
    pub pretrain_minutes: f64,
    /// Held-out expert episodes per task for the offline validation at the end.
    #[arg(long, default_value_t = 2)]
    pub val_episodes: usize,
    /// Run the held-out check every N optimiser steps (0: only at the end).
    #[arg(long, default_value_t = 250)]
    pub val_every: usize,
    /// Diagnostic: replace every frame's tokens by the tower's pre-training
    /// targets computed from the renderer's labels (a perfect tower), to tell
    /// tower problems from LLM / head problems. The checkpoint is then useless
    /// on real frames.
    #[arg(long)]
    pub oracle_tokens: bool,
    /// Diagnostic: train only the action head for N steps on the renderer's
    /// labels of the nearest person as its condition, report the held-out
    /// check, and stop.
    #[arg(long, default_value_t = 0)]
    pub head_probe: usize,
    /// Who labels the tracking samples: the privileged expert (the recipe), or
    /// for diagnostics the camera-limited or reactive expert.
    #[arg(long, value_enum, default_value_t = Teacher::Expert)]
    pub teacher: Teacher,
    /// β, the weight of the auxiliary plan read-out from the LLM's last
    /// hidden state (training only; 0: SPEC §1's loss alone).
    #[arg(long, default_value_t = 0.0)]
    pub plan_probe: f64,
    /// γ, the weight of the auxiliary target read-out from the LLM's last
    /// hidden state: whether the person the instruction describes is in the
    /// current frame, its bearing and depth, from the renderer's labels
    /// (training only; 0: none).
    #[arg(long, default_value_t = 0.0)]
    pub target_probe: f64,
    /// At the end, check how much of the instruction's target (seen, bearing)
    /// the condition carries on the held-out episodes: ridge read-outs fitted
    /// on this many evenly spaced training samples (0: off). With
    /// `--stop-after 0` it checks the `--init` checkpoint as it is.
    #[arg(long, default_value_t = 0)]
    pub target_check: usize,
    /// With `--target-check`: score it on this many fresh DT episodes
    /// (expert-driven, a seed of their own, encoded by the tower) instead of
    /// the held-out episodes (0), for more frames where the target is not the
    /// nearest person.
    #[arg(long, default_value_t = 0)]
    pub check_episodes: usize,
    /// Draw the tracking samples whose described target is not the nearest
    /// of two or more people in view (the renderer's labels; DT's choice at
    /// its hardest) this many times as often (1: no change).
    #[arg(long, default_value_t = 1)]
    pub not_nearest_repeat: usize,
    /// Draw the tracking samples whose teacher plan's forward extent lies in
    /// its tails (at most the `--far-tail` quantile: backing off from a near
    /// target; at least the 1 − `--far-tail` one: striding after a far one)
    /// this many times as often, on top of `--not-nearest-repeat` (1: no
    /// change): the plans a condition without the target's distance
    /// compresses towards the mean.
    #[arg(long, default_value_t = 1)]
    pub far_repeat: usize,
    /// With `--far-repeat`: the share of samples in each tail (0 < q < 0.5).
    #[arg(long, default_value_t = 0.2)]
    pub far_tail: f64,
    /// With `--target-probe`: the weight of the target's ln depth against
    /// its bearing in the read-out's loss (1: alike; the depth varies about
    /// a third as much, so its share is small at 1).
    #[arg(long, default_value_t = 1.0)]
    pub target_depth_weight: f64,
    /// Soft anchor labels for the classifier (τ in metres: anchor k's target
    /// ∝ exp(−(d_k − d_min)/τ)); 0 or less: one-hot on the nearest anchor (SPEC §1).
    #[arg(long, default_value_t = 0.0)]
    pub soft_anchors: f64,
    /// Start the projector, LLM and action head from this checkpoint folder
    /// (tensors of the same name and shape; the anchors are fitted anew) and
    /// keep its tokenizer.
    #[arg(long)]
    pub init: Option<PathBuf>,
    /// With `--init`: keep its anchors and trajectory normalisation instead
    /// of fitting them anew, so its action head is continued, not re-aimed.
    #[arg(long, requires = "init")]
    pub keep_anchors: bool,
    /// Reuse the frozen vision tower of this checkpoint folder (an earlier
    /// run's pre-training) instead of pre-training one.
    #[arg(long)]
    pub tower: Option<PathBuf>,
    /// Closed-loop check at every held-out check: this many STT and DT
    /// episodes (seed `--loop-seed`) driven by the model; the checkpoint with
    /// the best mean tracking rate is kept in `OUT/best` (0: off).
    #[arg(long, default_value_t = 0)]
    pub loop_check: usize,
    /// DAgger: each of these checkpoints (comma-separated: the iterations so
    /// far, whose samples DAgger aggregates) drives `--dagger-episodes` more
    /// episodes per task (seeds of its own), handing blocks of steps to the
    /// expert at rate `--dagger-beta`; every state reached is labelled by
    /// `--teacher` and added to the expert episodes' samples.
    #[arg(long, value_delimiter = ',')]
    pub dagger: Vec<PathBuf>,
    /// Student-driven episodes per task and checkpoint (with `--dagger`).
    #[arg(long, default_value_t = 20)]
    pub dagger_episodes: usize,
    /// β: probability that the expert drives a 10-step block of a DAgger episode.
    #[arg(long, default_value_t = 0.3)]
    pub dagger_beta: f32,
    /// DAgger drive cache: each `--dagger` checkpoint's episodes are replayed
    /// from `DIR/<index>-<name>.safetensors` when it was recorded from the
    /// same weights and options (seed, episodes, tasks, step limit,
    /// perturbation, β), and driven and recorded there otherwise. A replay
    /// skips the checkpoint's forward passes (most of the collection time);
    /// the states are the same, labelled by this run's `--teacher`.
    #[arg(long)]
    pub drives: Option<PathBuf>,
    /// Draw the tracking samples whose current frame shows two or more
    /// people this many times as often as the others (1: a uniform draw,
    /// the recipe): the samples where the instruction, not "the nearest
    /// person", decides whom to follow (DT's and AT's choice).
    #[arg(long, default_value_t = 1)]
    pub choice_repeat: usize,
    /// Cache of the collected aggregate and its tokens (`DIR/items.json`,
    /// `DIR/tokens.safetensors`; needs `--tower`): loaded when written under
    /// the same collection options, `--dagger` checkpoints and tower, else
    /// collected and written there. Skips the collection and the encoding
    /// (≈ 38 minutes of a run on k3's aggregate).
    #[arg(long, requires = "tower")]
    pub data_cache: Option<PathBuf>,
    /// More expert episodes per task of `--extra-tasks` (another seed),
    /// appended to the aggregate: many distinct scenes and targets for the
    /// instruction's choice among people at the cost of collection and
    /// encoding alone, without changing the `--data-cache` key (needs `--tower`).
    #[arg(long, default_value_t = 0, requires = "tower")]
    pub extra_episodes: usize,
    /// Tasks of `--extra-episodes` (comma-separated).
    #[arg(long, value_enum, value_delimiter = ',', default_values_t = [Task::Dt])]
    pub extra_tasks: Vec<Task>,
    /// Cache of the `--extra-episodes` and their tokens (as `--data-cache`,
    /// under its own key).
    #[arg(long, requires = "extra_episodes")]
    pub extra_cache: Option<PathBuf>,
    /// Episode seed of the closed-loop check (disjoint from training and
    /// from the evaluation's seed 1000).
    #[arg(long, default_value_t = 4242)]
    pub loop_seed: u64,
}

/// Closed-loop check of the checkpoint in `dir`: `episodes` STT and DT
/// episodes of `seed`, driven by the model as `trackvla eval` drives it.
/// Returns (task, SR, TR) per task.
fn closed_loop_check(
    dir: &std::path::Path,
    episodes: usize,
    seed: u64,
) -> anyhow::Result<Vec<(Task, f32, f32)>> {
    use crate::sim::eval::{evaluate, Batch, RunOptions};
    use crate::sim::policy::{ModelPolicy, Policy};
    let model = std::sync::Arc::new(crate::model::loader::load_model(
        &dir.to_string_lossy(),
        &LoadOptions::default(),
    )?);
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

/// Overwrites the cached tokens of every frame with its [`cell_targets`]
/// (fine) and their average pooling (coarse).
fn oracle_tokens(
    bank: &mut crate::train::FrameBank,
    labels: &[crate::train::pretrain::FrameLabels],
    c: usize,
    fine: usize,
    coarse: usize,
    dev: &candle_core::Device,
) -> anyhow::Result<()> {
    if labels.len() != bank.len() || c < crate::train::pretrain::TARGET_DIMS {
        anyhow::bail!(
            "oracle tokens need one label set per frame ({} for {}) and a tower of at least {} channels ({c})",
            labels.len(),
            bank.len(),
            crate::train::pretrain::TARGET_DIMS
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

/// Every word the simulator's language can produce, so held-out text has no unknowns.
fn base_corpus() -> Vec<String> {
    let mut v: Vec<String> = NamedColor::ALL
        .iter()
        .map(|c| c.name().to_string())
        .collect();
    v.extend(
        [
            "Follow the person man woman first you see",
            "Track the in the shirt and pants wearing a",
            "zero one two three four five many yes no left right",
        ]
        .map(String::from),
    );
    v
}

/// Per-channel (x, y, θ) offset and scale mapping the 2nd–98th percentile
/// range of the data to [−1, 1] with 10 % margin. Min/max would let a few
/// extreme plans (backing off, turning round a corner) squeeze the common
/// lateral offsets into a sliver of the range the head can hardly resolve.
fn normalisation(trajs: &[Vec<[f32; 3]>]) -> ([f32; 3], [f32; 3]) {
    let mut off = [0f32; 3];
    let mut sc = [1f32; 3];
    for c in 0..3 {
        let mut v: Vec<f32> = trajs
            .iter()
            .flatten()
            .map(|w| w[c])
            .filter(|x| x.is_finite())
            .collect();
        if v.len() < 2 {
            continue;
        }
        v.sort_by(|a, b| a.total_cmp(b));
        let q = |p: f64| v[((v.len() - 1) as f64 * p).round() as usize];
        let (lo, hi) = (q(0.02), q(0.98));
        if hi > lo {
            off[c] = 0.5 * (lo + hi);
            sc[c] = 0.55 * (hi - lo);
        }
    }
    (off, sc)
}

/// Draws loss curves (log scale, one colour per series, each smoothed with a
/// running mean over 1 % of the run) as a PNG, with a light grey line at every
/// power of ten and a grey line at each step of `marks` (where joined logs meet).
fn plot_series(
    series: &[([u8; 3], Vec<f32>)],
    marks: &[usize],
    path: &std::path::Path,
) -> anyhow::Result<()> {
    let (w, h) = (800u32, 400u32);
    let mut img = image::RgbImage::from_pixel(w, h, image::Rgb([255, 255, 255]));
    let (lmin, lmax) = series
        .iter()
        .flat_map(|s| s.1.iter())
        .filter(|v| **v > 0.0 && v.is_finite())
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), v| {
            (a.min(v.log10()), b.max(v.log10()))
        });
    let len = series.iter().map(|s| s.1.len()).max().unwrap_or(0);
    if len == 0 || !lmin.is_finite() {
        img.save(path)?;
        return Ok(());
    }
    let n = len.max(2) as f32;
    let span = (lmax - lmin).max(1e-3);
    let y_of = |l: f32| (h as f32 - 10.0 - (l - lmin) / span * (h - 20) as f32) as i64;
    let x_of = |i: usize| (i as f32 / (n - 1.0) * (w - 20) as f32) as i64 + 10;
    for decade in (lmin.ceil() as i32)..=(lmax.floor() as i32) {
        let y = y_of(decade as f32);
        if (0..h as i64).contains(&y) {
            for x in 0..w {
                img.put_pixel(x, y as u32, image::Rgb([220, 220, 220]));
            }
        }
    }
    for &m in marks {
        let x = x_of(m);
        if (0..w as i64).contains(&x) {
            for y in (0..h).filter(|y| y % 6 < 3) {
                img.put_pixel(x as u32, y, image::Rgb([150, 150, 150]));
            }
        }
    }
    for (colour, vals) in series {
        let k = (vals.len() / 100).max(1);
        let mut prev: Option<(i64, i64)> = None;
        for i in (0..vals.len()).step_by(k) {
            let chunk = &vals[i..(i + k).min(vals.len())];
            let v = chunk.iter().sum::<f32>() / chunk.len() as f32;
            if v <= 0.0 || !v.is_finite() {
                continue;
            }
            let (x, y) = (x_of(i), y_of(v.log10()));
            if let Some((px, py)) = prev {
                let steps = (x - px).abs().max((y - py).abs()).max(1);
                for s in 0..=steps {
                    let xx = px + (x - px) * s / steps;
                    let yy = py + (y - py) * s / steps;
                    if xx >= 0 && yy >= 0 && (xx as u32) < w && (yy as u32) < h {
                        img.put_pixel(xx as u32, yy as u32, image::Rgb(*colour));
                    }
                }
            }
            prev = Some((x, y));
        }
    }
    img.save(path)?;
    Ok(())
}

/// Colours of the first to fourth curve of a plot: black, red, blue, green.
const CURVE_COLOURS: [[u8; 3]; 4] = [[0, 0, 0], [200, 30, 30], [30, 30, 200], [30, 150, 30]];

/// Plots four series of a log, taken from each row by `f`, in
/// [`CURVE_COLOURS`].
pub(crate) fn plot_rows<R>(
    rows: &[R],
    f: [fn(&R) -> f32; 4],
    path: &std::path::Path,
) -> anyhow::Result<()> {
    let series: Vec<([u8; 3], Vec<f32>)> = CURVE_COLOURS
        .iter()
        .zip(f)
        .map(|(c, f)| (*c, rows.iter().map(f).collect()))
        .collect();
    plot_series(&series, &[], path)
}

/// Flags of `trackvla plot`.
#[derive(clap::Args, Debug, Clone)]
pub struct PlotArgs {
    /// JSON-lines logs (`train_log.jsonl`, `pretrain_log.jsonl`), joined end
    /// to end in this order (a run continued with `--init` after another).
    #[arg(required = true)]
    pub logs: Vec<PathBuf>,
    /// Up to four numeric fields of each row, drawn black, red, blue, green.
    #[arg(long, value_delimiter = ',', default_values_t = ["loss".to_string(), "mse".to_string(), "bce".to_string(), "text".to_string()])]
    pub fields: Vec<String>,
    /// Output PNG.
    #[arg(long)]
    pub out: PathBuf,
}

/// Redraws a loss-curve PNG (as `loss.png`; dashed lines where logs meet) from logs, e.g. for a chain of
/// runs or one stopped before it wrote its own.
pub fn plot_main(a: PlotArgs) -> anyhow::Result<()> {
    anyhow::ensure!(
        !a.fields.is_empty() && a.fields.len() <= CURVE_COLOURS.len(),
        "--fields takes one to four names, got {}",
        a.fields.len()
    );
    let mut series: Vec<([u8; 3], Vec<f32>)> = CURVE_COLOURS
        .iter()
        .zip(&a.fields)
        .map(|(c, _)| (*c, Vec::new()))
        .collect();
    let mut marks = Vec::new();
    for path in &a.logs {
        if !series[0].1.is_empty() {
            marks.push(series[0].1.len());
        }
        let text =
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        for (i, line) in text
            .lines()
            .enumerate()
            .filter(|(_, l)| !l.trim().is_empty())
        {
            let row: serde_json::Value = serde_json::from_str(line)
                .with_context(|| format!("{}:{}: not JSON", path.display(), i + 1))?;
            for (field, (_, vals)) in a.fields.iter().zip(series.iter_mut()) {
                let v = row
                    .get(field)
                    .and_then(serde_json::Value::as_f64)
                    .with_context(|| {
                        format!("{}:{}: no numeric field {field:?}", path.display(), i + 1)
                    })?;
                vals.push(v as f32);
            }
        }
    }
    plot_series(&series, &marks, &a.out)?;
    eprintln!(
        "{}: {} rows of {}",
        a.out.display(),
        series[0].1.len(),
        a.fields.join(", ")
    );
    Ok(())
}

/// Collects the aggregate `a` asks for: the expert episodes, each `--dagger`
/// checkpoint's episodes (replayed from `--drives` where recorded) and the
/// held-out episodes.
fn collect_aggregate(
    a: &TrainArgs,
    cfg: &TrackVlaConfig,
    grid: usize,
    copts: &CollectOptions,
) -> anyhow::Result<(crate::train::data::Collected, crate::train::data::Collected)> {
    let bar = progress(a.episodes * a.tasks.len(), "collect", "episodes");
    let mut data = collect(&cfg.vision, grid, copts, || bar.inc(1))?;
    bar.finish();
    for (k, dir) in a.dagger.iter().enumerate() {
        let student = std::sync::Arc::new(crate::model::loader::load_model(
            &dir.to_string_lossy(),
            &LoadOptions::default(),
        )?);
        anyhow::ensure!(
            student.config.vision.image_size == cfg.vision.image_size,
            "--dagger {}: its frames are {} px, this config's {}",
            dir.display(),
            student.config.vision.image_size,
            cfg.vision.image_size
        );
        let mut dopts = CollectOptions {
            episodes: a.dagger_episodes,
            seed: a.seed ^ 0xDA66_0000_0000 ^ ((k as u64) << 24),
            student: Some(Student {
                model: student,
                beta: a.dagger_beta,
                block: DAGGER_BLOCK,
            }),
            ..copts.clone()
        };
        let cache = match &a.drives {
            Some(root) => {
                let name = dir.file_name().map_or_else(
                    || "checkpoint".to_string(),
                    |n| n.to_string_lossy().into_owned(),
                );
                let key = crate::train::drives::DriveKey {
                    model_hash: crate::train::drives::checkpoint_hash(dir)?,
                    seed: dopts.seed,
                    episodes: dopts.episodes,
                    tasks: dopts.tasks.clone(),
                    max_steps: dopts.max_steps,
                    perturb: dopts.perturb,
                    beta: a.dagger_beta,
                    block: DAGGER_BLOCK,
                };
                Some((root.join(format!("{k}-{name}.safetensors")), key))
            }
            None => None,
        };
        if let Some((path, key)) = &cache {
            if let Some(d) = crate::train::drives::load(path, key)? {
                tracing::info!(path = %path.display(), "replaying recorded drives");
                dopts.replay = Some(std::sync::Arc::new(d));
            }
        }
        let replayed = dopts.replay.is_some();
        let bar = progress(a.dagger_episodes * a.tasks.len(), "dagger", "episodes");
        let d = collect(&cfg.vision, grid, &dopts, || bar.inc(1))?;
        bar.finish();
        if let Some((path, key)) = cache.as_ref().filter(|_| !replayed) {
            crate::train::drives::save(path, key, &d.drives)?;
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
        data.append(d);
    }
    // Held-out episodes (another seed) for the offline check at the end.
    let vopts = CollectOptions {
        episodes: a.val_episodes,
        seed: a.seed ^ 0x5A17_0000_0000,
        track_stride: 5,
        ..copts.clone()
    };
    let val = collect(&cfg.vision, grid, &vopts, || {})?;
    Ok((data, val))
}

/// What the aggregate of `a` depends on besides the code (the key of
/// `--data-cache`): the collection options, each `--dagger` checkpoint's
/// weights and the frozen tower whose tokens are cached.
fn aggregate_key(
    a: &TrainArgs,
    cfg: &TrackVlaConfig,
    copts: &CollectOptions,
    tower: &crate::model::TrackVla,
) -> anyhow::Result<serde_json::Value> {
    let dagger = a
        .dagger
        .iter()
        .map(|d| {
            Ok(serde_json::json!({
                "name": d.file_name().map(|n| n.to_string_lossy().into_owned()),
                "hash": crate::train::drives::checkpoint_hash(d)?,
            }))
        })
        .collect::<crate::error::Result<Vec<_>>>()?;
    let mut key = collection_key(cfg, copts, tower)?;
    key.extend([
        (
            "val_episodes".to_string(),
            serde_json::json!(a.val_episodes),
        ),
        ("dagger".to_string(), serde_json::json!(dagger)),
        (
            "dagger_episodes".to_string(),
            serde_json::json!(a.dagger_episodes),
        ),
        ("dagger_beta".to_string(), serde_json::json!(a.dagger_beta)),
    ]);
    Ok(serde_json::Value::Object(key))
}

/// What one collection's samples and tokens depend on besides the code: its
/// options, the config's frame shapes and the frozen tower (the shared part of
/// the `--data-cache` and `--extra-cache` keys).
fn collection_key(
    cfg: &TrackVlaConfig,
    copts: &CollectOptions,
    tower: &crate::model::TrackVla,
) -> anyhow::Result<serde_json::Map<String, serde_json::Value>> {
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

/// The `--extra-episodes` (expert-driven, `--extra-tasks`, their own seed)
/// and their tokens from `tower`'s frozen tower (crops dropped): loaded from
/// `--extra-cache` when written there under the same options and tower,
/// else collected, encoded and written there.
fn extra_aggregate(
    a: &TrainArgs,
    cfg: &TrackVlaConfig,
    grid: usize,
    copts: &CollectOptions,
    tower: &crate::model::TrackVla,
) -> anyhow::Result<(crate::train::data::Collected, FrameBank)> {
    let eopts = CollectOptions {
        tasks: a.extra_tasks.clone(),
        episodes: a.extra_episodes,
        seed: a.seed ^ 0xE47A_0000_0000,
        student: None,
        replay: None,
        ..copts.clone()
    };
    let mut key = collection_key(cfg, &eopts, tower)?;
    key.insert("extra".to_string(), serde_json::Value::Bool(true));
    let key = serde_json::Value::Object(key);
    if let Some(dir) = &a.extra_cache {
        if let Some(agg) = crate::train::aggregate::load(dir, &key, tower.dtype())? {
            tracing::info!(dir = %dir.display(), "loaded the cached extra episodes");
            return Ok((agg.data, agg.bank));
        }
    }
    let bar = progress(eopts.episodes * eopts.tasks.len(), "extra", "episodes");
    let mut data = collect(&cfg.vision, grid, &eopts, || bar.inc(1))?;
    bar.finish();
    let bank = encode_frames(tower, &data.crops, 32)?;
    if let Some(dir) = &a.extra_cache {
        let empty = (
            crate::train::data::Collected::default(),
            FrameBank::default(),
        );
        crate::train::aggregate::save(dir, &key, (&data, &bank), (&empty.0, &empty.1))?;
        tracing::info!(dir = %dir.display(), "cached the extra episodes and their tokens");
    }
    data.crops = Vec::new();
    Ok((data, bank))
}

/// The frozen tower's content hash, which names the tokens a cache holds.
fn tower_hash(tower: &crate::model::TrackVla) -> anyhow::Result<String> {
    let named: Vec<(String, candle_core::Tensor)> = crate::train::pretrain::tower_vars(tower)?
        .into_iter()
        .map(|(k, v)| (k, v.as_tensor().clone()))
        .collect();
    Ok(crate::train::aggregate::tensors_hash(&named)?)
}

/// Steps per driver block of a DAgger episode (in the drive cache's key too).
const DAGGER_BLOCK: usize = 10;

/// Runs the whole training recipe.
pub fn train_main(a: TrainArgs) -> anyhow::Result<()> {
    let t_start = Instant::now();
    let mut cfg = match TrackVlaConfig::preset(&a.config) {
        Some(c) => c,
        None => TrackVlaConfig::from_file(std::path::Path::new(&a.config))?,
    };
    let opts = LoadOptions {
        seed: a.seed,
        ..Default::default()
    };
    // The vision tower is the first stage drawn from the seeded generator, so
    // this collection model and the trained model share its frozen weights.
    let preset_tok =
        tokenizers::Tokenizer::from_bytes(PRESET_TOKENIZER).map_err(|e| anyhow::anyhow!("{e}"))?;
    let collector = load_for_training(cfg.clone(), preset_tok, &opts)?;
    let grid = cfg.pooling.fine_grid;
    let copts = CollectOptions {
        tasks: a.tasks.clone(),
        episodes: a.episodes,
        seed: a.seed,
        max_steps: a.max_steps,
        perturb: a.perturb,
        teacher: a.teacher,
        vqa_frames: a.vqa_frames.min(cfg.history_frames),
        ..Default::default()
    };
    // A reused tower is loaded first, so that the aggregate cache's key names it.
    if let Some(dir) = &a.tower {
        let n = crate::train::pretrain::load_tower(&dir.join("model.safetensors"), &collector)
            .with_context(|| format!("loading the tower of {}", dir.display()))?;
        tracing::info!(from = %dir.display(), tensors = n, "reusing a pre-trained tower");
    }
    let cache = match &a.data_cache {
        Some(dir) => Some((dir, aggregate_key(&a, &cfg, &copts, &collector)?)),
        None => None,
    };
    let cached = match &cache {
        Some((dir, key)) => crate::train::aggregate::load(dir, key, collector.dtype())?,
        None => None,
    };
    let (mut data, mut val, cached_banks) = match cached {
        Some(agg) => {
            tracing::info!(dir = ?a.data_cache, "loaded the cached aggregate and its tokens");
            (agg.data, agg.val, Some((agg.bank, agg.val_bank)))
        }
        None => {
            let (d, v) = collect_aggregate(&a, &cfg, grid, &copts)?;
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
    let extra = match a.extra_episodes {
        0 => None,
        _ => Some(extra_aggregate(&a, &cfg, grid, &copts, &collector)?),
    };

    // Vision tower pre-training on the collected frames, then frozen.
    std::fs::create_dir_all(&a.out)?;
    let mut pre_rows = Vec::new();
    if a.tower.is_none() && a.pretrain_steps > 0 {
        let bar = progress(a.pretrain_steps, "pretrain", "steps");
        let popts = PretrainOptions {
            steps: a.pretrain_steps,
            batch: a.pretrain_batch,
            lr: a.pretrain_lr,
            seed: a.seed,
            ..Default::default()
        };
        let pre_deadline = Instant::now() + Duration::from_secs_f64(a.pretrain_minutes * 60.0);
        let mut pre_log =
            std::io::BufWriter::new(std::fs::File::create(a.out.join("pretrain_log.jsonl"))?);
        pre_rows = pretrain_tower(
            &collector,
            &data.crops,
            &data.labels,
            &popts,
            Some(pre_deadline),
            |r| {
                bar.inc(1);
                if r.step % 10 == 0 {
                    bar.set_message(format!(
                        "loss {:.4} (cover {:.4} colour {:.4} acc {:.2} frame {:.4} rest {:.4})",
                        r.loss, r.cover, r.colour, r.colour_acc, r.frame, r.rest
                    ));
                }
                if let Ok(s) = serde_json::to_string(r) {
                    let _ = writeln!(pre_log, "{s}");
                }
            },
        )?;
        bar.finish();
        pre_log.flush()?;
        // pretrain_loss.png: total, cover, colour, frame.
        plot_rows(
            &pre_rows,
            [|r| r.loss, |r| r.cover, |r| r.colour, |r| r.frame],
            &a.out.join("pretrain_loss.png"),
        )?;
    }

    // Vocabulary, normalisation and anchors from the data.
    let corpus: Vec<String> = base_corpus()
        .into_iter()
        .chain(data.texts.iter().cloned())
        .chain(extra.iter().flat_map(|(e, _)| e.texts.iter().cloned()))
        .collect();
    // Starting from a checkpoint keeps its vocabulary, so its embeddings line up.
    let tok_json = match &a.init {
        Some(dir) => std::fs::read_to_string(dir.join("tokenizer.json"))
            .with_context(|| format!("reading {}/tokenizer.json", dir.display()))?,
        None => vocab::build_tokenizer_json(corpus.iter().map(|s| s.as_str()))?,
    };
    let tok = tokenizers::Tokenizer::from_bytes(tok_json.as_bytes())
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    cfg.llm.vocab_size = tok.get_vocab_size(true);
    cfg.llm.tie_word_embeddings = true;
    let trajs: Vec<Vec<[f32; 3]>> = data.track.iter().map(|t| t.waypoints.clone()).collect();
    // `--keep-anchors`: the head's anchors and normalisation come from `--init`.
    let keep = a.init.as_ref().filter(|_| a.keep_anchors);
    let (off, sc) = match keep {
        Some(dir) => {
            let c = TrackVlaConfig::from_file(&dir.join("config.json"))?;
            let h = c
                .action_head
                .context("--init checkpoint has no action head")?;
            (h.traj_offset, h.traj_scale)
        }
        None => normalisation(&trajs),
    };
    let head = cfg
        .action_head
        .as_mut()
        .context("config has no action head")?;
    head.traj_offset = off;
    head.traj_scale = sc;
    let k = head.num_anchors;
    if a.history_frames > 0 {
        cfg.history_frames = a.history_frames;
        tracing::info!(
            frames = a.history_frames,
            "history window of the trained model"
        );
    }
    let model = load_for_training(cfg.clone(), tok, &opts)?;
    copy_tower(&collector, &model)?;
    if let Some(dir) = &a.init {
        let vars = crate::train::trainable_vars(&model)?;
        let n = crate::train::pretrain::load_vars(&dir.join("model.safetensors"), &vars, false)
            .with_context(|| format!("initialising from {}", dir.display()))?;
        tracing::info!(from = %dir.display(), set = n, of = vars.len(), "initialised from a checkpoint");
    }
    drop(collector);
    let (mut bank, mut val_bank) = match cached_banks {
        Some(banks) => banks,
        None => {
            let bank = encode_frames(&model, &data.crops, 32)?;
            let val_bank = encode_frames(&model, &val.crops, 32)?;
            if let Some((dir, key)) = &cache {
                crate::train::aggregate::save(dir, key, (&data, &bank), (&val, &val_bank))?;
                tracing::info!(dir = %dir.display(), "cached the aggregate and its tokens");
            }
            (bank, val_bank)
        }
    };
    // The crops are in the banks now.
    data.crops = Vec::new();
    if let Some((e, b)) = extra {
        tracing::info!(
            frames = e.labels.len(),
            track = e.track.len(),
            vqa = e.vqa.len(),
            "appended the extra expert episodes"
        );
        data.append(e);
        bank.coarse.extend(b.coarse);
        bank.fine.extend(b.fine);
    }
    if a.history_frames > 0 {
        data.window_vqa(cfg.history_frames);
        val.window_vqa(cfg.history_frames);
    }
    if a.oracle_tokens {
        let c = cfg.vision.hidden_size;
        for (b, labels) in [(&mut bank, &data.labels), (&mut val_bank, &val.labels)] {
            oracle_tokens(b, labels, c, grid, cfg.pooling.coarse_grid, model.device())?;
        }
        tracing::warn!(
            "diagnostic run: the LLM sees the renderer's perfect tokens, not the tower's"
        );
    }
    // How much of the nearest person's bearing and ln depth the mean fine
    // token tells (held-out; the bearing's in-sample too), and a perfect
    // tower's.
    let (r2, r2_fit, r2_ceiling, depth_r2, depth_r2_ceiling) = {
        use crate::train::pretrain::{
            mean_tokens, nearest_r2, perfect_mean_tokens, NearestValue::*,
        };
        let c = cfg.vision.hidden_size;
        let (fit, held) = (mean_tokens(&bank)?, mean_tokens(&val_bank)?);
        let (pfit, pheld) = (
            perfect_mean_tokens(&data.labels, c),
            perfect_mean_tokens(&val.labels, c),
        );
        let (f, h) = ((&fit[..], &data.labels[..]), (&held[..], &val.labels[..]));
        let (pf, ph) = ((&pfit[..], &data.labels[..]), (&pheld[..], &val.labels[..]));
        (
            nearest_r2(f, h, Bearing)?,
            nearest_r2(f, f, Bearing)?,
            nearest_r2(pf, ph, Bearing)?,
            nearest_r2(f, h, LnDepth)?,
            nearest_r2(pf, ph, LnDepth)?,
        )
    };
    tracing::info!(
        depth_r2,
        depth_r2_ceiling,
        "nearest person's ln depth from the mean fine token (R² held-out, perfect tower)"
    );
    for wp in [2, 9] {
        for lags in [&[][..], &[3, 10]] {
            let (e, c) = crate::train::label_ridge_final_err(
                (&data.track, &data.labels),
                (&val.track, &val.labels),
                lags,
                wp,
            )?;
            tracing::info!(
                wp,
                ?lags,
                ridge_err_m = e,
                const_err_m = c,
                "label ridge ceiling"
            );
        }
    }
    // How much of each plan value (waypoints 5 and 10) a perfect reader of
    // the nearest person's labels could predict.
    for wp in [4usize, 9] {
        let r2 = crate::train::label_ridge_r2(
            (&data.track, &data.labels),
            (&val.track, &val.labels),
            wp,
        )?;
        tracing::info!(
            wp,
            x = r2[0],
            y = r2[1],
            theta = r2[2],
            "plan value R² from perfect labels"
        );
    }
    let sample_seed = a.sample_seed.unwrap_or(a.seed);
    if a.head_probe > 0 {
        let popts = TrainOptions {
            steps: a.head_probe,
            batch_track: a.batch,
            lambda: a.lambda,
            lr: a.lr,
            warmup_steps: (a.head_probe / 30).max(10),
            seed: sample_seed,
            ..Default::default()
        };
        let (side, err, cerr) = crate::train::head_probe(
            &model,
            (&data.track, &data.labels),
            (&val.track, &val.labels),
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
        return Ok(());
    }
    let colour_acc = crate::train::pretrain::cell_colour_acc(&val_bank, &val.labels)?;
    tracing::info!(colour_acc, "held-out cell colour accuracy of the tower");
    tracing::info!(
        r2,
        r2_fit,
        r2_ceiling,
        "nearest person's bearing from the mean fine token (R² held-out, in-sample)"
    );
    match keep {
        Some(dir) => load_anchors(&model, &dir.join("model.safetensors"))?,
        None => {
            let flat: Vec<Vec<f32>> = trajs
                .iter()
                .map(|t| t.iter().flatten().copied().collect())
                .collect();
            set_anchors(&model, &kmeans::kmeans_pp(&flat, k, 50, a.seed))?;
        }
    }

    // Optimisation.
    let topts = TrainOptions {
        steps: a.steps,
        batch_track: a.batch,
        batch_vqa: a.vqa_batch.unwrap_or(a.batch),
        lambda: a.lambda,
        lr: a.lr,
        warmup_steps: (a.steps / 30).max(10),
        seed: sample_seed,
        plan_probe: a.plan_probe,
        target_probe: a.target_probe,
        target_depth_weight: a.target_depth_weight,
        stop_after: a.stop_after,
        soft_anchor_temp: a.soft_anchors,
        ..Default::default()
    };
    let log_path = a.out.join("train_log.jsonl");
    let mut val_log = std::fs::File::create(a.out.join("val_log.jsonl"))?;
    let mut log_file = std::io::BufWriter::new(std::fs::File::create(&log_path)?);
    let log_val = |step: usize, v: &crate::train::Validation, out: &mut std::fs::File| {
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
        if let Ok(s) = serde_json::to_string(&serde_json::json!({"step": step, "validation": v})) {
            let _ = writeln!(out, "{s}");
            let _ = out.flush();
        }
    };
    if a.val_every > 0 {
        match validate(&model, &val_bank, &val.track, 16) {
            Ok(v) => log_val(0, &v, &mut val_log),
            Err(e) => tracing::warn!("validation failed: {e}"),
        }
    }
    // Closed-loop checks: the checkpoint is written to OUT/check, driven
    // through the episodes, and copied to OUT/best when its mean TR is the best so far.
    let mut best_tr = f32::NEG_INFINITY;
    let mut loop_log = std::fs::File::create(a.out.join("loop_log.jsonl"))?;
    let mut loop_check = |step: usize| -> anyhow::Result<()> {
        let check = a.out.join("check");
        crate::model::loader::save_checkpoint(&model, tok_json.as_bytes(), &check, DType::F32)?;
        let t = Instant::now();
        let res = closed_loop_check(&check, a.loop_check, a.loop_seed)?;
        let tr = res.iter().map(|r| r.2).sum::<f32>() / res.len().max(1) as f32;
        let row = serde_json::json!({
            "step": step,
            "episodes_per_task": a.loop_check,
            "seed": a.loop_seed,
            "tasks": res.iter().map(|(t, sr, tr)| serde_json::json!({"task": t.name(), "sr": sr, "tr": tr})).collect::<Vec<_>>(),
            "mean_tr": tr,
            "secs": t.elapsed().as_secs_f64(),
        });
        writeln!(loop_log, "{row}")?;
        loop_log.flush()?;
        tracing::info!(step, mean_tr = tr, ?res, "closed-loop check");
        if tr > best_tr {
            best_tr = tr;
            let best = a.out.join("best");
            std::fs::create_dir_all(&best)?;
            for f in ["config.json", "model.safetensors", "tokenizer.json"] {
                std::fs::copy(check.join(f), best.join(f))?;
            }
            std::fs::write(best.join("step.txt"), format!("{step}\n"))?;
        }
        Ok(())
    };
    let (drawn, crowded) =
        crate::train::repeat_choice_samples(&data.track, &data.labels, a.choice_repeat);
    tracing::info!(
        crowded,
        of = data.track.len(),
        repeat = a.choice_repeat,
        drawn_from = drawn.len(),
        "tracking samples with two or more people in view (--choice-repeat)"
    );
    let (mut drawn, mut targets) = (drawn, Vec::new());
    let tails = match a.far_repeat > 1 {
        true => Some(
            crate::train::plan_extent_tails(&data.track, a.far_tail).ok_or_else(|| {
                anyhow::anyhow!("--far-tail must lie in (0, 0.5) and the aggregate hold plans")
            })?,
        ),
        false => None,
    };
    let (mut not_nearest, mut far) = (0usize, 0usize);
    for t in std::mem::take(&mut drawn) {
        let (l, c) = crate::train::target::sample_label(&t, &data.labels);
        let other = crate::train::target::not_nearest(l, c);
        not_nearest += usize::from(other);
        let tail = tails.is_some_and(|b| crate::train::in_extent_tails(&t, b));
        far += usize::from(tail);
        let n = match other {
            true => a.not_nearest_repeat.max(1),
            false => 1,
        } * match tail {
            true => a.far_repeat,
            false => 1,
        };
        for _ in 0..n {
            drawn.push(t.clone());
            targets.push(l);
        }
    }
    tracing::info!(
        not_nearest,
        repeat = a.not_nearest_repeat,
        drawn_from = drawn.len(),
        "tracking samples whose target is not the nearest of two or more people (--not-nearest-repeat)"
    );
    if let Some((lo, hi)) = tails {
        tracing::info!(
            far,
            lo,
            hi,
            repeat = a.far_repeat,
            "tracking samples whose plan's forward extent is in its tails (--far-repeat)"
        );
    }
    if a.target_probe > 0.0 {
        let count = |f: fn(&crate::train::target::TargetLabel) -> bool| {
            targets.iter().filter(|t| f(t)).count()
        };
        tracing::info!(
            seen = count(|t| matches!(t, crate::train::target::TargetLabel::Seen { .. })),
            unseen = count(|t| *t == crate::train::target::TargetLabel::Unseen),
            unknown = count(|t| *t == crate::train::target::TargetLabel::Unknown),
            "target read-out labels (--target-probe)"
        );
    }
    let bar = progress(a.steps, "train", "steps");
    let deadline = t_start + Duration::from_secs_f64(a.minutes * 60.0);
    let rows = crate::train::train_targeted(
        &model,
        &bank,
        &drawn,
        &targets,
        &data.vqa,
        &topts,
        Some(deadline),
        |r| {
            bar.inc(1);
            if r.step % 10 == 0 {
                bar.set_message(format!(
                    "loss {:.3} (mse {:.4} bce {:.4} text {:.3} probe {:.4} target {:.3})",
                    r.loss, r.mse, r.bce, r.text, r.probe, r.target
                ));
            }
            if a.val_every > 0 && (r.step + 1) % a.val_every == 0 {
                match validate(&model, &val_bank, &val.track, 16) {
                    Ok(v) => log_val(r.step + 1, &v, &mut val_log),
                    Err(e) => tracing::warn!("validation failed: {e}"),
                }
                if a.loop_check > 0 {
                    match loop_check(r.step + 1) {
                        Ok(()) => {}
                        Err(e) => tracing::warn!("closed-loop check failed: {e}"),
                    }
                }
            }
            // Flushed every step (seconds apart), so a stopped run keeps its log.
            if let Ok(s) = serde_json::to_string(r) {
                let _ = writeln!(log_file, "{s}");
                let _ = log_file.flush();
            }
        },
    )?;
    bar.finish();
    log_file.flush()?;
    crate::model::loader::save_checkpoint(&model, tok_json.as_bytes(), &a.out, DType::F32)?;
    if a.loop_check > 0 && a.val_every > 0 && rows.len() % a.val_every != 0 {
        if let Err(e) = loop_check(rows.len()) {
            tracing::warn!("closed-loop check failed: {e}");
        }
    }
    // loss.png: total, MSE, BCE, text.
    plot_rows(
        &rows,
        [|r| r.loss, |r| r.mse, |r| r.bce, |r| r.text],
        &a.out.join("loss.png"),
    )?;
    let v = validate(&model, &val_bank, &val.track, 16)?;
    eprintln!(
        "held-out: {} samples, anchor acc {:.3}, final-waypoint error {:.3} m (constant plan {:.3} m), side acc {:.3}",
        v.samples, v.anchor_acc, v.final_err_m, v.const_final_err_m, v.side_acc
    );
    let vqa = crate::train::vqa_accuracy(&model, &val_bank, &val.vqa)?;
    eprintln!("held-out VQA: {vqa}");
    let readout = match a.target_check {
        0 => None,
        n => {
            let label = crate::train::target::sample_label;
            let len = data.track.len();
            let fit: Vec<_> = (0..n.min(len))
                .map(|i| &data.track[i * len / n.min(len).max(1)])
                .map(|t| {
                    let (l, c) = label(t, &data.labels);
                    (t, l, c)
                })
                .collect();
            let fresh = match a.check_episodes {
                0 => None,
                e => {
                    let copts = CollectOptions {
                        tasks: vec![Task::Dt],
                        episodes: e,
                        seed: a.seed ^ 0xC4EC_0000_0000,
                        max_steps: a.max_steps,
                        perturb: a.perturb,
                        teacher: a.teacher,
                        track_stride: 5,
                        vqa_frames: a.vqa_frames.min(cfg.history_frames),
                        ..Default::default()
                    };
                    let c = collect(&cfg.vision, grid, &copts, || {})?;
                    let b = encode_frames(&model, &c.crops, 32)?;
                    Some((c, b))
                }
            };
            let (held_set, held_bank) = match &fresh {
                Some((c, b)) => (c, b),
                None => (&val, &val_bank),
            };
            let held: Vec<_> = held_set
                .track
                .iter()
                .map(|t| {
                    let (l, c) = label(t, &held_set.labels);
                    (t, l, c)
                })
                .collect();
            let r = crate::train::target::readout_check(&model, (&bank, fit), (held_bank, held))?;
            eprintln!(
                "target read-out (fit {} / held-out {}): bearing R² {:.3}, MAE {:.3} (constant {:.3}); crowded ({}) MAE {:.3} (constant {:.3}); target not the nearest ({}): {:.3} from it, {:.3} from the nearest (the tower's reading, {}: {:.3} / {:.3}); seen acc {:.3} (majority {:.3}); ln depth R² {:.3}, MAE {:.3} (constant {:.3}; the tower's reading, {}: R² {:.3}, MAE {:.3}, constant {:.3})",
                r.fit_samples, r.held_out_samples, r.bearing_r2, r.bearing_mae, r.const_bearing_mae,
                r.crowded_samples, r.crowded_bearing_mae, r.crowded_const_bearing_mae,
                r.not_nearest_samples, r.not_nearest_to_target_mae, r.not_nearest_to_nearest_mae,
                r.tower_samples, r.tower_to_target_mae, r.tower_to_nearest_mae, r.seen_acc, r.majority_seen_acc,
                r.depth_r2, r.depth_mae, r.const_depth_mae, r.tower_depth_samples, r.tower_depth_r2,
                r.tower_depth_mae, r.tower_const_depth_mae
            );
            Some(r)
        }
    };
    let pre_last = pre_rows.len().saturating_sub(50);
    let pre_tail = &pre_rows[pre_last..];
    let tail_mean = |f: fn(&crate::train::pretrain::PretrainRow) -> f32| {
        pre_tail.iter().map(f).sum::<f32>() / pre_tail.len().max(1) as f32
    };
    let meta = serde_json::json!({
        "validation": v,
        "vqa": vqa,
        "target_readout": readout,
        "pretrain": {
            "steps_run": pre_rows.len(), "batch": a.pretrain_batch, "lr": a.pretrain_lr,
            "last50_loss": tail_mean(|r| r.loss), "last50_colour_acc": tail_mean(|r| r.colour_acc),
            "mean_token_bearing_r2": r2, "mean_token_bearing_r2_in_sample": r2_fit,
            "target_bearing_r2": r2_ceiling, "held_out_cell_colour_acc": colour_acc,
            "mean_token_depth_r2": depth_r2, "target_depth_r2": depth_r2_ceiling,
        },
        "seed": a.seed, "episodes_per_task": a.episodes, "max_steps": a.max_steps,
        "perturb": a.perturb, "frames": bank.len(), "val_samples": val.track.len(), "track_samples": data.track.len(),
        "vqa_samples": data.vqa.len(), "steps_run": rows.len(), "options": topts,
        "choice_repeat": a.choice_repeat, "crowded_track_samples": crowded,
        "not_nearest_repeat": a.not_nearest_repeat, "not_nearest_track_samples": not_nearest,
        "far_repeat": a.far_repeat, "far_tail": a.far_tail, "far_tails": tails, "far_track_samples": far,
        "minutes_total": t_start.elapsed().as_secs_f64() / 60.0,
    });
    std::fs::write(
        a.out.join("train_meta.json"),
        serde_json::to_string_pretty(&meta)?,
    )?;
    eprintln!(
        "wrote {} ({} steps, {:.1} min)",
        a.out.display(),
        rows.len(),
        t_start.elapsed().as_secs_f64() / 60.0
    );
    Ok(())
}

/// Flags of `trackvla vqa-eval`.
#[derive(clap::Args, Debug, Clone)]
pub struct VqaEvalArgs {
    /// Checkpoint folder or preset.
    #[arg(long, default_value = "weights/tiny")]
    pub model: String,
    /// Expert episodes per task whose recognition questions are asked.
    #[arg(long, default_value_t = 10)]
    pub episodes: usize,
    /// Episode seed (training uses 0..=99 and their held-out derivations).
    #[arg(long, default_value_t = 1000)]
    pub seed: u64,
    /// Frames each question is asked over (the last N up to the current
    /// one, as a session's VQA sees them; 1: the current frame alone).
    #[arg(long, default_value_t = 32)]
    pub vqa_frames: usize,
    /// Print the result as one JSON line.
    #[arg(long)]
    pub json: bool,
}

/// Held-out recognition accuracy of a checkpoint: the simulator's questions
/// about expert episodes of `--seed`, answered from the frames by greedy decoding.
pub fn vqa_eval_main(a: VqaEvalArgs) -> anyhow::Result<()> {
    let model = crate::model::loader::load_model(&a.model, &LoadOptions::default())?;
    let copts = CollectOptions {
        episodes: a.episodes,
        seed: a.seed,
        perturb: 0.0,
        track_stride: usize::MAX,
        vqa_frames: a.vqa_frames.min(model.config.history_frames),
        ..Default::default()
    };
    let bar = progress(a.episodes * copts.tasks.len(), "collect", "episodes");
    let data = collect(
        &model.config.vision,
        model.config.pooling.fine_grid,
        &copts,
        || bar.inc(1),
    )?;
    bar.finish();
    let bank = encode_frames(&model, &data.crops, 32)?;
    let acc = crate::train::vqa_accuracy(&model, &bank, &data.vqa)?;
    if a.json {
        println!("{}", serde_json::to_string(&acc)?);
    } else {
        println!("{acc}");
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `--keep-anchors` reads back exactly the anchors a checkpoint was
    /// saved with, and refuses a count that does not match the config.
    #[test]
    fn load_anchors_round_trip_through_a_checkpoint() {
        let cfg = TrackVlaConfig::preset("tiny").unwrap();
        let model_with = |cfg: TrackVlaConfig| {
            let tok = tokenizers::Tokenizer::from_bytes(PRESET_TOKENIZER).unwrap();
            load_for_training(cfg, tok, &LoadOptions::default()).unwrap()
        };
        let model = model_with(cfg.clone());
        let head = cfg.action_head.as_ref().unwrap();
        let (k, nw) = (head.num_anchors, head.num_waypoints);
        let centres: Vec<Vec<f32>> = (0..k)
            .map(|i| (0..nw * 3).map(|j| (i * 31 + j) as f32 * 0.01).collect())
            .collect();
        set_anchors(&model, &centres).unwrap();
        let dir = tempfile::tempdir().unwrap();
        crate::model::loader::save_checkpoint(&model, PRESET_TOKENIZER, dir.path(), DType::F32)
            .unwrap();
        let path = dir.path().join("model.safetensors");
        let fresh = model_with(cfg.clone());
        load_anchors(&fresh, &path).unwrap();
        let anchors = |m: &crate::model::TrackVla| -> Vec<Vec<f32>> {
            let map = m.var_map().unwrap();
            let data = map.data().lock().unwrap();
            let v = data.get("model.action_head.anchors").unwrap();
            v.as_tensor().flatten_from(1).unwrap().to_vec2().unwrap()
        };
        assert_eq!(anchors(&fresh), centres);
        let mut more = cfg;
        more.action_head.as_mut().unwrap().num_anchors = k + 1;
        assert!(load_anchors(&model_with(more), &path).is_err());
    }

    /// Joined logs make one PNG; a missing field or a non-JSON row is an
    /// error that names the file and line.
    #[test]
    fn plot_joins_logs_and_names_bad_rows() {
        let dir = tempfile::tempdir().unwrap();
        let a = dir.path().join("a.jsonl");
        let b = dir.path().join("b.jsonl");
        let rows = |k: f32| -> String {
            (0..30)
                .map(|i| format!("{{\"loss\":{},\"mse\":{}}}\n", k / (i + 1) as f32, 0.1))
                .collect()
        };
        std::fs::write(&a, rows(10.0)).unwrap();
        std::fs::write(&b, rows(1.0)).unwrap();
        let out = dir.path().join("p.png");
        let args = |logs: Vec<PathBuf>, fields: &[&str]| PlotArgs {
            logs,
            fields: fields.iter().map(|s| s.to_string()).collect(),
            out: out.clone(),
        };
        plot_main(args(vec![a.clone(), b.clone()], &["loss", "mse"])).unwrap();
        let img = image::open(&out).unwrap().to_rgb8();
        assert_eq!(img.dimensions(), (800, 400));
        // The black loss curve and the grey seam where the logs meet are drawn.
        let black = img.pixels().filter(|p| p.0 == [0, 0, 0]).count();
        let seam = img.pixels().filter(|p| p.0 == [150, 150, 150]).count();
        assert!(black > 100 && seam > 100, "black {black}, seam {seam}");
        let e = plot_main(args(vec![a.clone()], &["loss", "bce"])).unwrap_err();
        assert!(
            e.to_string().contains("a.jsonl:1") && e.to_string().contains("bce"),
            "{e}"
        );
        std::fs::write(&b, "{\"loss\":1}\nnot json\n").unwrap();
        let e = plot_main(args(vec![b.clone()], &["loss"])).unwrap_err();
        assert!(e.to_string().contains("b.jsonl:2"), "{e}");
        assert!(plot_main(args(vec![a], &[])).is_err());
    }
}
