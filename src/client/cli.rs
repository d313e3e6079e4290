//! `trackvla client`: flags → [`ClientConfig`], source and sink, then
//! [`run_client`] until Ctrl-C / SIGTERM or the end of the frames.

use std::path::PathBuf;
use std::time::Duration;

use super::{
    run_client, ClientConfig, CommandSink, DirSource, FrameSource, JsonLinesSink, SimRobot,
    TeeSink, UdpSink,
};
use crate::control::{PurePursuitConfig, UnicycleLimits};
use crate::sim::Task;

/// Flags of `trackvla client` (see docs/CLIENT.md).
#[derive(clap::Args, Debug, Clone)]
pub struct ClientArgs {
    /// Base URL of `trackvla serve`.
    #[arg(long, default_value = "http://127.0.0.1:8080")]
    pub server: String,
    /// Bearer key when the server has one.
    #[arg(long, env = "TRACKVLA_API_KEY", hide_env_values = true)]
    pub api_key: Option<String>,
    /// What to follow. With `--source sim` the episode's instruction is the default.
    #[arg(long)]
    pub instruction: Option<String>,
    /// A folder of .jpg/.jpeg/.png frames (sent in name order), or `sim`.
    #[arg(long)]
    pub source: String,
    /// Frames per second sent.
    #[arg(long, default_value_t = 10.0)]
    pub fps: f32,
    /// Start over at the end of the folder.
    #[arg(long = "loop")]
    pub looping: bool,
    /// Frame size sent (frames are resized to it) and JPEG quality.
    #[arg(long, default_value_t = 640)]
    pub width: u32,
    #[arg(long, default_value_t = 480)]
    pub height: u32,
    #[arg(long, default_value_t = 80)]
    pub quality: u8,
    /// Control rate, Hz.
    #[arg(long, default_value_t = 50.0)]
    pub control_hz: f32,
    /// Look-ahead along the plan, seconds.
    #[arg(long, default_value_t = 0.4)]
    pub lookahead: f32,
    /// Velocity limits: forward, backward (≥ 0, applied as −x), yaw rate.
    #[arg(long, default_value_t = 1.0)]
    pub v_max: f32,
    #[arg(long, default_value_t = 0.3)]
    pub v_back: f32,
    #[arg(long, default_value_t = 1.5)]
    pub w_max: f32,
    /// Acceleration limits, m/s² and rad/s².
    #[arg(long, default_value_t = 2.0)]
    pub a_max: f32,
    #[arg(long, default_value_t = 6.0)]
    pub alpha_max: f32,
    /// Stand still when no reply arrived for this many milliseconds.
    #[arg(long, default_value_t = 500)]
    pub timeout_ms: u64,
    /// Also (or, with --quiet, only) send each command as a JSON datagram here.
    #[arg(long)]
    pub udp: Option<String>,
    /// No JSON lines on stdout.
    #[arg(long)]
    pub quiet: bool,
    /// Resume this session id (a new one is created if the server does not know it).
    #[arg(long)]
    pub session: Option<String>,
    /// Anchor-noise seed of the session.
    #[arg(long)]
    pub seed: Option<u64>,
    /// `--source sim`: task and seed of the episode.
    #[arg(long, value_enum, default_value = "stt")]
    pub sim_task: Task,
    #[arg(long, default_value_t = 0)]
    pub sim_seed: u64,
    /// Stop after this many seconds (default: until Ctrl-C or the end of the frames).
    #[arg(long)]
    pub duration: Option<f64>,
}

impl ClientArgs {
    /// The checked configuration (instruction given separately: the sim may supply it).
    pub fn config(&self, instruction: String) -> anyhow::Result<ClientConfig> {
        anyhow::ensure!(
            self.fps > 0.0 && self.control_hz > 0.0,
            "--fps and --control-hz must be > 0"
        );
        anyhow::ensure!(
            self.width >= 8 && self.height >= 8,
            "--width/--height must be at least 8"
        );
        anyhow::ensure!(
            (1..=100).contains(&self.quality),
            "--quality must be 1..=100"
        );
        anyhow::ensure!(
            self.v_max > 0.0 && self.v_back >= 0.0 && self.w_max > 0.0,
            "velocity limits must be positive"
        );
        anyhow::ensure!(
            self.a_max > 0.0 && self.alpha_max > 0.0,
            "acceleration limits must be positive"
        );
        anyhow::ensure!(self.lookahead > 0.0, "--lookahead must be > 0");
        Ok(ClientConfig {
            server: self.server.clone(),
            api_key: self.api_key.clone(),
            instruction,
            session: self.session.clone(),
            seed: self.seed,
            width: self.width,
            height: self.height,
            jpeg_quality: self.quality,
            fps: self.fps,
            control_hz: self.control_hz,
            controller: PurePursuitConfig {
                lookahead_s: self.lookahead,
                limits: UnicycleLimits {
                    v_max: self.v_max,
                    v_min: -self.v_back,
                    w_max: self.w_max,
                    a_max: self.a_max,
                    alpha_max: self.alpha_max,
                },
                ..PurePursuitConfig::default()
            },
            plan_timeout: Duration::from_millis(self.timeout_ms),
            ..ClientConfig::default()
        })
    }
}

/// Runs `trackvla client` on a fresh tokio runtime.
pub fn client_main(args: ClientArgs) -> anyhow::Result<()> {
    let mut sinks: Vec<Box<dyn CommandSink>> = Vec::new();
    if !args.quiet {
        sinks.push(Box::new(JsonLinesSink(std::io::stdout())));
    }
    if let Some(addr) = &args.udp {
        sinks.push(Box::new(UdpSink::connect(addr)?));
    }
    let (source, instruction): (Box<dyn FrameSource>, Option<String>) = if args.source == "sim" {
        let robot = SimRobot::new(args.sim_task, args.sim_seed);
        sinks.push(Box::new(robot.actuator()));
        tracing::info!(instruction = %robot.instruction, "simulator episode");
        (Box::new(robot.camera()), Some(robot.instruction.clone()))
    } else {
        let dir = DirSource::open(&PathBuf::from(&args.source), args.looping)?;
        tracing::info!(frames = dir.len(), "frames folder");
        (Box::new(dir), None)
    };
    let instruction =
        args.instruction.clone().or(instruction).ok_or_else(|| {
            anyhow::anyhow!("--instruction is required (except with --source sim)")
        })?;
    let config = args.config(instruction)?;
    let duration = args.duration;
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    let report = rt.block_on(async move {
        let shutdown = async move {
            let timer = async {
                match duration {
                    Some(s) => tokio::time::sleep(Duration::from_secs_f64(s.max(0.0))).await,
                    None => std::future::pending::<()>().await,
                }
            };
            tokio::select! {
                _ = crate::server::cli::shutdown_signal() => {}
                _ = timer => {}
            }
        };
        run_client(config, source, Box::new(TeeSink(sinks)), shutdown).await
    })?;
    eprintln!("{}", serde_json::to_string(&report)?);
    Ok(())
}
