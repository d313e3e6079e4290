//! `trackvla`: track, vqa, init, serve, profile, parity and the other subcommands.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use anyhow::Context;
use candle_core::DType;
use clap::{Parser, Subcommand, ValueEnum};

use trackvla::device::DtypeArg;

use trackvla::model::loader::{load_model, LoadOptions};
use trackvla::model::preprocess::{decode_image, ImageLimits};
use trackvla::model::{track_dump, Noise, TrackVla};
use trackvla::protocol::{TimingMs, TrackReply, VqaReply};

#[derive(Parser)]
#[command(
    name = "trackvla",
    version,
    about = "TrackVLA vision-language-action model: track, answer, serve"
)]
struct Cli {
    /// CPU threads of the model's compute (matmuls, attention, the packed
    /// kernel); default: `RAYON_NUM_THREADS` if set, else one per core.
    #[arg(long, global = true, env = "RAYON_NUM_THREADS")]
    threads: Option<usize>,
    #[command(subcommand)]
    cmd: Cmd,
}

/// Storage dtype of `trackvla init`.
#[derive(Clone, Copy, ValueEnum)]
enum Dtype {
    F32,
    F16,
    Bf16,
}

impl From<Dtype> for DType {
    fn from(d: Dtype) -> Self {
        match d {
            Dtype::F32 => DType::F32,
            Dtype::F16 => DType::F16,
            Dtype::Bf16 => DType::BF16,
        }
    }
}

#[derive(clap::Args)]
struct ModelArgs {
    /// Checkpoint folder, or a preset name (`tiny`, `trackvla-7b`) for random weights.
    #[arg(long, default_value = "weights/tiny")]
    model: String,
    /// Compute dtype; auto: bf16 on CUDA and, for full-width models, on a CPU
    /// with AVX-512 BF16; else f32 (stored bf16/f16/f32 weights are converted
    /// at load).
    #[arg(long, value_enum, default_value = "auto")]
    dtype: DtypeArg,
    /// Quantize the LLM's linear layers at load (q8_0 | q4k).
    #[arg(long, value_enum)]
    quantize: Option<trackvla::model::loader::Quantize>,
    /// auto (CUDA if present, else CPU), cpu, cuda or cuda:N (CUDA needs a
    /// build with `--features cuda`, tools/build-cuda.sh).
    #[arg(long, default_value = "auto")]
    device: String,
}

#[derive(Subcommand)]
enum Cmd {
    /// One tracking step over FRAMEs (oldest first; the last is the current frame).
    Track {
        #[command(flatten)]
        model: ModelArgs,
        #[arg(long)]
        instruction: String,
        /// Seed of the anchor noise.
        #[arg(long, default_value_t = 0, conflicts_with = "zero_noise")]
        seed: u64,
        /// Denoise from the anchors without noise.
        #[arg(long)]
        zero_noise: bool,
        /// Write every SPEC §3 tensor to this safetensors file.
        #[arg(long)]
        dump: Option<PathBuf>,
        /// Then time the step (current frame's decode, vision, LLM, head) this many
        /// times and print the median per-stage times as a second JSON line.
        #[arg(long, default_value_t = 0)]
        repeat: usize,
        #[arg(required = true)]
        frames: Vec<PathBuf>,
    },
    /// Answer a question about FRAMEs (oldest first).
    Vqa {
        #[command(flatten)]
        model: ModelArgs,
        #[arg(long)]
        question: String,
        #[arg(required = true)]
        frames: Vec<PathBuf>,
    },
    /// Write a checkpoint folder with seeded random weights for a preset config.
    Init {
        /// Preset name (`tiny`) or a config.json path.
        #[arg(long, default_value = "tiny")]
        config: String,
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Storage dtype of the written tensors.
        #[arg(long, value_enum, default_value = "f16")]
        dtype: Dtype,
    },
    /// Serve the model over HTTP and WebSocket (SPEC §4; see docs/SERVER.md).
    Serve(trackvla::server::cli::ServeArgs),
    /// Closed-loop evaluation in the simulator: SR/TR/CR (see docs/SIM.md).
    Eval(trackvla::sim::cli::EvalArgs),
    /// Train the tiny TrackVLA in the simulator and write a checkpoint folder.
    Train(Box<trackvla::train::cli::TrainArgs>),
    /// The training recipe with diagnostics that measure rather than train
    /// (perfect tokens, the head alone, label ceilings, the target read-out).
    TrainDiag(Box<trackvla::train::diag::TrainDiagArgs>),
    /// Redraw a loss-curve PNG from training logs (several runs end to end).
    Plot(trackvla::train::plot::PlotArgs),
    /// Re-train a checkpoint's vision tower on frames of many simulator scenes
    /// (for `train --tower`); reports held-out colour and bearing checks.
    PretrainTower(trackvla::train::tower::TowerArgs),
    /// Held-out recognition (VQA) accuracy of a checkpoint on simulator episodes.
    VqaEval(trackvla::train::cli::VqaEvalArgs),
    /// Robot client: stream frames, follow the trajectories at 50 Hz (see docs/CLIENT.md).
    Client(trackvla::client::cli::ClientArgs),
    /// Median per-stage times of one tracking step and one VQA token on any
    /// model, device and dtype (see docs/PERFORMANCE.md).
    Profile(trackvla::bench::profile::ProfileArgs),
    /// The committed PyTorch fixtures checked on a device and dtype (the CPU
    /// tests' bounds); exits non-zero on a failure.
    Parity(trackvla::bench::parity::ParityArgs),
    /// Load generator: N emulated robots against a server (see docs/PERFORMANCE.md).
    Bench(trackvla::bench::BenchArgs),
    /// Simulator tools: training datasets, render benchmark (see docs/SIM.md).
    Sim {
        #[command(subcommand)]
        cmd: trackvla::sim::cli::SimCmd,
    },
}

fn load(args: &ModelArgs) -> anyhow::Result<TrackVla> {
    let device = trackvla::device::parse_device(&args.device)?;
    let opts = LoadOptions {
        dtype: args
            .dtype
            .resolve(&device, trackvla::model::loader::llm_width(&args.model)),
        quantize: args.quantize,
        device,
        ..Default::default()
    };
    let t = Instant::now();
    let mut m =
        load_model(&args.model, &opts).with_context(|| format!("loading model {}", args.model))?;
    tracing::info!(
        model = %args.model,
        secs = t.elapsed().as_secs_f64(),
        device = %trackvla::engine::device_name(m.device()),
        dtype = m.dtype_name(),
        cpu_kernel = m.cpu_kernel().map(|k| k.name()),
        "model loaded"
    );
    // The CLI prints stage times: make them device times.
    m.set_synced_timing(true);
    Ok(m)
}

fn read_frames(paths: &[PathBuf]) -> anyhow::Result<Vec<image::RgbImage>> {
    paths
        .iter()
        .map(|p| {
            let bytes =
                std::fs::read(p).with_context(|| format!("reading frame {}", p.display()))?;
            decode_image(&bytes, ImageLimits::default())
                .with_context(|| format!("frame {}", p.display()))
        })
        .collect()
}

use trackvla::elapsed_ms as ms;

fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.cmd {
        Cmd::Track {
            model,
            instruction,
            seed,
            zero_noise,
            dump,
            repeat,
            frames,
        } => {
            let m = load(&model)?;
            let t0 = Instant::now();
            let images = read_frames(&frames)?;
            let decode = ms(t0);
            let t1 = Instant::now();
            let enc = m.encode_images(&images)?;
            m.stage_boundary()?;
            let vision = ms(t1);
            let toks = enc.frames()?;
            let (current, history) = toks.split_last().context("no frames")?;
            let noise = if zero_noise {
                Noise::Zero
            } else {
                Noise::Seed(seed)
            };
            let out = m.track(history, current, &instruction, &noise)?;
            if let Some(path) = dump {
                trackvla::dump::save(&track_dump(&enc, &out)?, &path)?;
            }
            let dt = m
                .config
                .action_head
                .as_ref()
                .map(|a| a.waypoint_dt)
                .unwrap_or(0.0);
            let reply = TrackReply {
                session_id: None,
                frame_index: (frames.len() - 1) as u64,
                waypoints: out.best.clone(),
                dt,
                score: out.best_score,
                anchor: out.best_index,
                timing_ms: TimingMs {
                    decode,
                    vision,
                    llm: out.times.llm_ms,
                    action: out.times.action_ms,
                    total: ms(t0),
                },
                dropped_frames: None,
            };
            println!("{}", serde_json::to_string(&reply)?);
            if repeat > 0 {
                let last = frames.last().context("no frames")?;
                let bytes = std::fs::read(last)?;
                let times = trackvla::bench::time_track_step(
                    &m,
                    history,
                    &bytes,
                    &instruction,
                    &noise,
                    repeat,
                )?;
                println!("{}", serde_json::to_string(&times)?);
            }
        }
        Cmd::Vqa {
            model,
            question,
            frames,
        } => {
            let m = load(&model)?;
            let images = read_frames(&frames)?;
            let enc = m.encode_images(&images)?;
            let out = m.vqa(&enc.frames()?, &question)?;
            println!(
                "{}",
                serde_json::to_string(&VqaReply { answer: out.answer })?
            );
        }
        Cmd::Init {
            config,
            out,
            seed,
            dtype,
        } => {
            trackvla::model::loader::write_random_checkpoint(&config, &out, seed, dtype.into())?;
            eprintln!("wrote {}", out.display());
        }
        Cmd::Serve(args) => {
            trackvla::tune_allocator_for_serving();
            trackvla::server::cli::serve_main(args)?
        }
        Cmd::Eval(args) => trackvla::sim::cli::run_eval(args)?,
        Cmd::Train(args) => trackvla::train::cli::train_main(*args)?,
        Cmd::TrainDiag(args) => trackvla::train::diag::train_diag_main(*args)?,
        Cmd::Plot(args) => trackvla::train::plot::plot_main(args)?,
        Cmd::PretrainTower(args) => trackvla::train::tower::pretrain_tower_main(args)?,
        Cmd::VqaEval(args) => trackvla::train::cli::vqa_eval_main(args)?,
        Cmd::Client(args) => trackvla::client::cli::client_main(args)?,
        Cmd::Profile(args) => trackvla::bench::profile::profile_main(args)?,
        Cmd::Parity(args) => trackvla::bench::parity::parity_main(args)?,
        Cmd::Bench(args) => trackvla::bench::bench_main(args)?,
        Cmd::Sim { cmd } => trackvla::sim::cli::run_sim(cmd)?,
    }
    Ok(())
}

fn main() -> ExitCode {
    trackvla::tune_allocator();
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    if let Err(e) = trackvla::set_compute_threads(cli.threads) {
        eprintln!("error: {e:#}");
        return ExitCode::FAILURE;
    }
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
