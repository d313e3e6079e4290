//! The `trackvla eval` and `trackvla sim …` subcommands. `main.rs` only
//! dispatches here.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

use anyhow::Context;
use clap::{Args, Subcommand, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};
use serde::Serialize;

use super::dataset::{write_dataset, DatasetOptions};
use super::episode::{episode_seed, EpisodeSpec, Sim, SimConfig, Task};
use super::eval::{evaluate, Batch, EpisodeResult, RunOptions, StepTimes, JPEG_QUALITY};
use super::expert::Expert;
use super::http::ServerPolicy;
use super::metrics::Summary;
use super::policy::{BaselinePolicy, ExpertPolicy, ModelPolicy, Policy, StandStill};
use super::render::{encode_jpeg, Renderer};
use super::SimError;
use crate::model::loader::{load_model, LoadOptions};
use crate::model::preprocess::{decode_image, ImageLimits};

/// Which policy drives the robot.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum PolicyKind {
    /// The TrackVLA model (in-process, or the server given by --server).
    Model,
    /// The privileged expert.
    Expert,
    /// The expert limited to what the camera saw (last sighting of the
    /// target, velocity from sightings): the ceiling of a teacher whose
    /// labels a frame-reading student could predict.
    ExpertCamera,
    /// The camera-limited expert without extrapolation: heads for the last sighting.
    ExpertReactive,
    /// The reactive expert that dead-reckons an unseen target from its last
    /// seen velocity (for at most 3 s, never through a wall).
    ExpertAnticipating,
    /// Colour detector + visual servoing, from pixels only.
    Baseline,
    /// Never moves.
    Standstill,
}

/// `trackvla eval`: closed-loop evaluation on generated episodes.
#[derive(Debug, Args)]
pub struct EvalArgs {
    #[arg(long, value_enum)]
    pub task: Task,
    #[arg(long, default_value_t = 100)]
    pub episodes: usize,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[arg(long, value_enum, default_value = "model")]
    pub policy: PolicyKind,
    /// Checkpoint folder or preset, for `--policy model` in-process.
    #[arg(long, default_value = "weights/tiny")]
    pub model: String,
    /// Evaluate a running server (SPEC §4 HTTP API) instead of loading the model.
    #[arg(long)]
    pub server: Option<String>,
    /// Bearer token for the server.
    #[arg(long, env = "TRACKVLA_API_KEY", hide_env_values = true)]
    pub api_key: Option<String>,
    /// Print the summary as one JSON object.
    #[arg(long)]
    pub json: bool,
    /// Per-episode JSONL (default runs/eval/{task}-{policy}-seed{S}.jsonl).
    #[arg(long)]
    pub jsonl: Option<PathBuf>,
    /// Save a top-down PNG and a few frames per episode here.
    #[arg(long)]
    pub plot: Option<PathBuf>,
    #[arg(long, default_value_t = 500)]
    pub max_steps: usize,
    /// Worker threads (episodes run in parallel; results do not depend on it).
    #[arg(long, default_value_t = 1)]
    pub jobs: usize,
}

/// `trackvla sim …`
#[derive(Debug, Subcommand)]
pub enum SimCmd {
    /// Write training samples and VQA pairs from expert episodes.
    Dataset(DatasetArgs),
    /// Time rendering, JPEG, decoding and simulation steps; optionally save a frame.
    Bench(BenchArgs),
}

#[derive(Debug, Args)]
pub struct DatasetArgs {
    /// Tasks (repeat or comma-separate; default all three).
    #[arg(long, value_enum, value_delimiter = ',')]
    pub task: Vec<Task>,
    /// Episodes per task.
    #[arg(long, default_value_t = 10)]
    pub episodes: usize,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[arg(long)]
    pub out: PathBuf,
    /// A tracking sample every this many steps.
    #[arg(long, default_value_t = 5)]
    pub stride: usize,
    /// Most previous frames per sample.
    #[arg(long, default_value_t = 32)]
    pub history: usize,
    #[arg(long, default_value_t = 500)]
    pub max_steps: usize,
}

#[derive(Debug, Args)]
pub struct BenchArgs {
    #[arg(long, value_enum, default_value = "dt")]
    pub task: Task,
    #[arg(long, default_value_t = 200)]
    pub frames: usize,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Save the first frame as PNG here.
    #[arg(long)]
    pub save: Option<PathBuf>,
}

/// The JSON printed by `trackvla eval --json`.
#[derive(Debug, Serialize)]
pub struct EvalReport {
    pub task: Task,
    pub policy: String,
    pub episodes: usize,
    pub seed: u64,
    pub sr: f32,
    pub tr: f32,
    pub cr: f32,
    pub mean_steps: f32,
    /// Mean per-step times over episodes, ms.
    pub timing: StepTimes,
    pub wall_s: f64,
    pub jsonl: PathBuf,
}

fn progress(n: u64, what: &str) -> ProgressBar {
    let pb = ProgressBar::new(n);
    if let Ok(style) =
        ProgressStyle::with_template("{msg} [{bar:30}] {pos}/{len} {elapsed_precise} eta {eta}")
    {
        pb.set_style(style.progress_chars("=> "));
    }
    pb.set_message(what.to_string());
    crate::progress::log_unattended(&pb);
    pb
}

/// Runs `trackvla eval`.
pub fn run_eval(args: EvalArgs) -> anyhow::Result<()> {
    let cfg = SimConfig {
        max_steps: args.max_steps,
        ..Default::default()
    };
    let label = match (args.policy, &args.server) {
        (PolicyKind::Model, Some(_)) => "server",
        (PolicyKind::Model, None) => "model",
        (PolicyKind::Expert, _) => "expert",
        (PolicyKind::ExpertCamera, _) => "expert-camera",
        (PolicyKind::ExpertReactive, _) => "expert-reactive",
        (PolicyKind::ExpertAnticipating, _) => "expert-anticipating",
        (PolicyKind::Baseline, _) => "baseline",
        (PolicyKind::Standstill, _) => "standstill",
    };
    let model = match (args.policy, &args.server) {
        (PolicyKind::Model, None) => {
            let t = Instant::now();
            let m = load_model(&args.model, &LoadOptions::default())
                .with_context(|| format!("loading model {}", args.model))?;
            tracing::info!(model = %args.model, secs = t.elapsed().as_secs_f64(), "model loaded");
            Some(Arc::new(m))
        }
        _ => None,
    };
    let server = args.server.clone();
    let api_key = args.api_key.clone();
    let kind = args.policy;
    let make = move || -> Result<Box<dyn Policy>, SimError> {
        Ok(match kind {
            PolicyKind::Expert => Box::new(ExpertPolicy::default()),
            PolicyKind::ExpertCamera => Box::new(ExpertPolicy(Expert::camera())),
            PolicyKind::ExpertReactive => Box::new(ExpertPolicy(Expert::reactive())),
            PolicyKind::ExpertAnticipating => Box::new(ExpertPolicy(Expert::anticipating())),
            PolicyKind::Baseline => Box::new(BaselinePolicy::default()),
            PolicyKind::Standstill => Box::new(StandStill),
            PolicyKind::Model => match (&server, &model) {
                (Some(url), _) => Box::new(ServerPolicy::new(url, api_key.clone())?),
                (None, Some(m)) => Box::new(ModelPolicy::new(m.clone())),
                (None, None) => {
                    return Err(SimError::Policy {
                        policy: "model".into(),
                        message: "no model loaded".into(),
                    })
                }
            },
        })
    };
    let jsonl = args.jsonl.clone().unwrap_or_else(|| {
        PathBuf::from(format!(
            "runs/eval/{}-{}-seed{}.jsonl",
            args.task.name(),
            label,
            args.seed
        ))
    });
    if let Some(dir) = jsonl.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let file =
        std::fs::File::create(&jsonl).with_context(|| format!("creating {}", jsonl.display()))?;
    let out = std::sync::Mutex::new(std::io::BufWriter::new(file));
    let pb = progress(
        args.episodes as u64,
        &format!("{} {}", args.task.name(), label),
    );
    let plot = args.plot.clone();
    let on_done = |r: &EpisodeResult| -> Result<(), SimError> {
        use std::io::Write;
        let line = serde_json::to_string(r)?;
        {
            // Flushed per episode: a watched or interrupted row shows every finished episode.
            let mut f = out.lock().unwrap_or_else(|e| e.into_inner());
            writeln!(f, "{line}")
                .and_then(|()| f.flush())
                .map_err(|e| SimError::io(&jsonl, e))?;
        }
        if let Some(dir) = &plot {
            super::plot::save_episode(r, dir)?;
        }
        pb.inc(1);
        Ok(())
    };
    let t = Instant::now();
    let opts = RunOptions {
        keep_frames: args.plot.is_some(),
    };
    let batch = Batch {
        task: args.task,
        episodes: args.episodes,
        seed: args.seed,
        cfg,
        opts,
        jobs: args.jobs,
    };
    let results = evaluate(&batch, &make, &on_done)?;
    pb.finish_and_clear();
    let metrics: Vec<_> = results.iter().map(|r| r.metrics).collect();
    let s = Summary::of(&metrics);
    let n = results.len().max(1) as f64;
    let mut timing = StepTimes::default();
    for r in &results {
        timing.render_ms += r.timing.render_ms / n;
        timing.jpeg_ms += r.timing.jpeg_ms / n;
        timing.policy_ms += r.timing.policy_ms / n;
        timing.sim_ms += r.timing.sim_ms / n;
    }
    let report = EvalReport {
        task: args.task,
        policy: label.to_string(),
        episodes: s.episodes,
        seed: args.seed,
        sr: s.sr,
        tr: s.tr,
        cr: s.cr,
        mean_steps: metrics.iter().map(|m| m.steps as f32).sum::<f32>() / n as f32,
        timing,
        wall_s: t.elapsed().as_secs_f64(),
        jsonl,
    };
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        println!(
            "{} {}: {} episodes  SR {:.3}  TR {:.3}  CR {:.3}  (mean {:.0} steps; per step: render {:.1} ms, jpeg {:.1} ms, policy {:.1} ms)",
            report.task.name(),
            report.policy,
            report.episodes,
            report.sr,
            report.tr,
            report.cr,
            report.mean_steps,
            timing.render_ms,
            timing.jpeg_ms,
            timing.policy_ms
        );
        println!("per-episode results: {}", report.jsonl.display());
    }
    Ok(())
}

/// Runs `trackvla sim …`.
pub fn run_sim(cmd: SimCmd) -> anyhow::Result<()> {
    match cmd {
        SimCmd::Dataset(a) => {
            let tasks = if a.task.is_empty() {
                vec![Task::Stt, Task::Dt, Task::At]
            } else {
                a.task.clone()
            };
            let opts = DatasetOptions {
                episodes: a.episodes,
                seed: a.seed,
                out: a.out.clone(),
                stride: a.stride,
                history: a.history,
                cfg: SimConfig {
                    max_steps: a.max_steps,
                    ..Default::default()
                },
                tasks,
            };
            let pb = progress((opts.episodes * opts.tasks.len()) as u64, "dataset");
            let sum = write_dataset(&opts, &|| pb.inc(1))?;
            pb.finish_and_clear();
            println!("{}", serde_json::to_string(&sum)?);
        }
        SimCmd::Bench(a) => bench(a)?,
    }
    Ok(())
}

#[derive(Debug, Serialize)]
struct BenchReport {
    frames: usize,
    width: u32,
    height: u32,
    render_ms: f64,
    jpeg_encode_ms: f64,
    jpeg_decode_ms: f64,
    jpeg_bytes: f64,
    expert_ms: f64,
    sim_step_ms: f64,
}

fn bench(a: BenchArgs) -> anyhow::Result<()> {
    let cfg = SimConfig::default();
    let mut renderer = Renderer::new(cfg.camera);
    let (mut render, mut enc, mut dec, mut bytes, mut expert_ms, mut step_ms) =
        (0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
    let mut n = 0usize;
    let mut episode = 0u64;
    while n < a.frames {
        let spec = EpisodeSpec::generate(a.task, episode_seed(a.seed, episode));
        episode += 1;
        let mut sim = Sim::new(spec, cfg);
        let mut expert = Expert::default();
        let mut judge = super::metrics::Judge::new(cfg.max_steps);
        while n < a.frames {
            let t = Instant::now();
            let img = renderer.render(&sim.spec.world, sim.robot, &sim.figures());
            render += ms(t);
            if n == 0 {
                if let Some(p) = &a.save {
                    img.save(p)
                        .with_context(|| format!("saving {}", p.display()))?;
                }
            }
            let t = Instant::now();
            let j = encode_jpeg(&img, JPEG_QUALITY)?;
            enc += ms(t);
            bytes += j.len() as f64;
            let t = Instant::now();
            let _ = decode_image(&j, ImageLimits::default())?;
            dec += ms(t);
            let t = Instant::now();
            let w = expert.act(&sim);
            expert_ms += ms(t);
            let t = Instant::now();
            let o = sim.apply(&w);
            step_ms += ms(t);
            n += 1;
            if judge.push(o).is_some() {
                break;
            }
        }
    }
    let k = n.max(1) as f64;
    let r = BenchReport {
        frames: n,
        width: cfg.camera.width,
        height: cfg.camera.height,
        render_ms: render / k,
        jpeg_encode_ms: enc / k,
        jpeg_decode_ms: dec / k,
        jpeg_bytes: bytes / k,
        expert_ms: expert_ms / k,
        sim_step_ms: step_ms / k,
    };
    println!("{}", serde_json::to_string(&r)?);
    Ok(())
}

use crate::elapsed_ms as ms;
