//! `trackvla train`: collect simulator data with the frozen vision tower,
//! build the word tokenizer, fit anchors and normalisation, train the
//! projector + LLM + action head, and write a checkpoint folder with a loss log
//! and loss-curve PNG. The flags become a checked [`TrainPlan`]
//! ([`crate::train::plan`]); [`crate::train::run`] runs its stages.
//! `trackvla vqa-eval` measures a checkpoint's recognition accuracy.

use std::path::PathBuf;

use crate::model::loader::{load_model, LoadOptions};
use crate::progress::bar as progress;
use crate::sim::episode::Task;
use crate::train::data::{collect, encode_frames, CollectOptions, Teacher};
use crate::train::plan::TrainPlan;

/// Flags of `trackvla train`: the recipe's, checked together by
/// [`TrainPlan::new`].
#[derive(clap::Args, Debug, Clone)]
pub struct TrainArgs {
    /// Output checkpoint folder.
    #[arg(long)]
    pub out: PathBuf,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Seed of the optimiser's batch draws and diffusion noise (default:
    /// `--seed`). A run continued (`--init`) on the same aggregate as its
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
    /// only, as tools/train_tiny.sh's stages f1–d5 train).
    #[arg(long, default_value_t = 32)]
    pub vqa_frames: usize,
    /// History window of the trained model (frames before the current one;
    /// 0: the config's, 32 for the tiny preset): tracking samples and
    /// recognition questions are fed over the last N frames, and the saved
    /// config serves with N. Applied after the collection, so `--data-cache`
    /// and `--extra-cache` still hit. Fewer history tokens make a step
    /// cheaper; k2's DT row over 1 or 8 frames is within noise of its row
    /// over 32 (docs/TRAINING.md).
    #[arg(long, default_value_t = 0)]
    pub history_frames: usize,
    /// Stop after this many optimiser steps, the schedule still spanning
    /// `--steps`: replays exactly a run that `--minutes` stopped early.
    #[arg(long)]
    pub stop_after: Option<usize>,
    /// Tracking samples per step (as many VQA samples: 1:1).
    #[arg(long, default_value_t = 8)]
    pub batch: usize,
    /// λ, the weight of the anchor classification loss (SPEC §1: 100;
    /// tools/train_tiny.sh trains with 1).
    #[arg(long, default_value_t = 100.0)]
    pub lambda: f64,
    /// VQA samples per step (default: as many as `--batch`, SPEC's 1:1).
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
    /// Who labels the tracking samples: the privileged expert, or one limited
    /// to the camera (tools/train_tiny.sh: the reactive expert up to k1, the
    /// anticipating one for k2).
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
    #[arg(long)]
    pub keep_anchors: bool,
    /// Reuse the frozen vision tower of this checkpoint folder (another
    /// run's pre-training) instead of pre-training one.
    #[arg(long)]
    pub tower: Option<PathBuf>,
    /// Closed-loop check at every held-out check: this many STT and DT
    /// episodes (seed `--loop-seed`) driven by the model; the checkpoint with
    /// the best mean tracking rate is kept in `OUT/best` (0: off; needs
    /// `--val-every` > 0).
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
    #[arg(long)]
    pub data_cache: Option<PathBuf>,
    /// More expert episodes per task of `--extra-tasks` (another seed),
    /// appended to the aggregate: many distinct scenes and targets for the
    /// instruction's choice among people at the cost of collection and
    /// encoding alone, without changing the `--data-cache` key (needs `--tower`).
    #[arg(long, default_value_t = 0)]
    pub extra_episodes: usize,
    /// Tasks of `--extra-episodes` (comma-separated).
    #[arg(long, value_enum, value_delimiter = ',', default_values_t = [Task::Dt])]
    pub extra_tasks: Vec<Task>,
    /// Cache of the `--extra-episodes` and their tokens (as `--data-cache`,
    /// under its own key).
    #[arg(long)]
    pub extra_cache: Option<PathBuf>,
    /// Episode seed of the closed-loop check (disjoint from training and
    /// from the evaluation's seed 1000).
    #[arg(long, default_value_t = 4242)]
    pub loop_seed: u64,
}

/// Runs the whole training recipe: the flags are checked as one plan
/// before any work, then the stages run in order.
pub fn train_main(a: TrainArgs) -> anyhow::Result<()> {
    let plan = TrainPlan::new(a)?;
    crate::train::run::run(&plan, &mut ())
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
    let model = load_model(&a.model, &LoadOptions::default())?;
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
