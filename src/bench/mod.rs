//! `trackvla bench`: a load generator that emulates N robots, each with its
//! own session and WebSocket stream, sending real JPEG frames (rendered by
//! the simulator at the GO2's 640×480, q80) at a fixed rate, and reports per
//! session the achieved FPS (answered frames per second), the latency from
//! sending a frame to its reply (p50/p90/p99/max, hdrhistogram), errors and
//! the frames the server dropped (newest frame wins), plus the total
//! throughput. `--json` prints the [`BenchReport`]; `--plot` draws latency
//! over time as a PNG.
//!
//! Latency is measured per answered frame: the stream answers frames in
//! order, and each reply's `dropped_frames` says how many sent frames were
//! skipped before it, so the reply is matched to its frame's send time.
//!
//! `--soak` runs [`soak`] instead: the same robots for a long time with a
//! mixed stream of hostile requests beside them ([`hostile`]), the server's
//! memory sampled ([`rss`]), then optionally a phase over capacity.

mod attacks;
pub mod hostile;
pub mod parity;
mod plot;
pub mod profile;
pub mod rss;
pub mod soak;
mod step;

use std::collections::VecDeque;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use futures_util::{SinkExt, StreamExt};
use hdrhistogram::Histogram;
use serde::{Deserialize, Serialize};
use tokio_tungstenite::tungstenite::Message;

use crate::client::{
    compress, connect_stream, parse_stream_message, ws_base, ClientError, CommandSink,
    ConnectError, FrameSource, PatternSource, SimRobot, StreamMessage,
};
use crate::protocol::{CreateSessionReply, CreateSessionRequest};
use crate::sim::Task;
pub use plot::plot_latency;
pub use step::{time_track_step, StepMedians};

/// Flags of `trackvla bench`.
#[derive(clap::Args, Debug, Clone)]
pub struct BenchArgs {
    #[arg(long, default_value = "http://127.0.0.1:8080")]
    pub server: String,
    #[arg(long, env = "TRACKVLA_API_KEY", hide_env_values = true)]
    pub api_key: Option<String>,
    /// Robots emulated at once [default: 1; with --soak 8].
    #[arg(long)]
    pub sessions: Option<usize>,
    /// Frames per second each robot sends [default: 10; with --soak 3].
    #[arg(long)]
    pub fps: Option<f64>,
    /// Seconds of sending [default: 10; with --soak 600].
    #[arg(long)]
    pub duration: Option<f64>,
    #[arg(long, default_value = "Follow the person")]
    pub instruction: String,
    #[arg(long, default_value_t = 640)]
    pub width: u32,
    #[arg(long, default_value_t = 480)]
    pub height: u32,
    #[arg(long, default_value_t = 80)]
    pub quality: u8,
    /// Distinct frames rendered beforehand (each robot cycles through them).
    #[arg(long, default_value_t = 20)]
    pub frames: usize,
    /// Synthetic frames instead of simulator renders.
    #[arg(long)]
    pub synthetic: bool,
    /// Print the report as JSON.
    #[arg(long)]
    pub json: bool,
    /// Draw latency over time into this PNG.
    #[arg(long)]
    pub plot: Option<PathBuf>,
    #[command(flatten)]
    pub soak: soak::SoakArgs,
}

/// Settings of [`run_bench`].
#[derive(Debug, Clone)]
pub struct BenchConfig {
    pub server: String,
    pub api_key: Option<String>,
    pub sessions: usize,
    pub fps: f64,
    pub duration: Duration,
    pub instruction: String,
    /// JPEG frames to send, cycled; robot k starts at frame k.
    pub frames: Vec<Vec<u8>>,
    /// After sending stops, how long to wait for the last replies.
    pub drain: Duration,
}

/// Latency percentiles, milliseconds.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
pub struct Latency {
    pub p50: f64,
    pub p90: f64,
    pub p99: f64,
    pub max: f64,
    pub mean: f64,
}

impl Latency {
    fn of(h: &Histogram<u64>) -> Self {
        if h.is_empty() {
            return Self::default();
        }
        let ms = |us: u64| us as f64 / 1e3;
        Self {
            p50: ms(h.value_at_quantile(0.5)),
            p90: ms(h.value_at_quantile(0.9)),
            p99: ms(h.value_at_quantile(0.99)),
            max: ms(h.max()),
            mean: h.mean() / 1e3,
        }
    }
}

/// One emulated robot's figures.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
pub struct SessionStats {
    pub session_id: String,
    pub frames_sent: u64,
    pub replies: u64,
    /// Answered frames per second of sending.
    pub fps: f64,
    pub latency_ms: Latency,
    /// Frames the server skipped because a newer one arrived first.
    pub dropped_frames: u64,
    /// Error replies and failed sends/connections, refusals excepted.
    pub errors: u64,
    /// Refusals for want of capacity (503: `queue_full`, `session_limit`,
    /// `shutting_down`), on the stream or at session creation.
    #[serde(default)]
    pub refused: u64,
    /// 429 answers to session creation, waited out and retried.
    #[serde(default)]
    pub rate_limited: u64,
    /// Frames sent but neither answered nor dropped when the run ended.
    pub unanswered: u64,
}

/// The whole run.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
pub struct BenchReport {
    pub sessions: usize,
    pub fps_per_session: f64,
    pub duration_s: f64,
    /// All answered frames per second.
    pub throughput_fps: f64,
    pub latency_ms: Latency,
    pub dropped_frames: u64,
    pub errors: u64,
    /// 503 refusals (see [`SessionStats::refused`]).
    #[serde(default)]
    pub refused: u64,
    /// Retried 429 answers to session creation.
    #[serde(default)]
    pub rate_limited: u64,
    /// Mean server-side stage times of the replies (`timing_ms`).
    pub server_ms: crate::protocol::TimingMs,
    pub per_session: Vec<SessionStats>,
    /// (seconds since start, latency ms, session) of every reply, for plots.
    #[serde(skip)]
    pub samples: Vec<(f64, f64, usize)>,
}

/// Renders `n` distinct frames (the simulator's camera while the people
/// walk), or a synthetic pattern, compressed to `w`×`h` JPEG at `quality`.
pub fn make_frames(
    n: usize,
    w: u32,
    h: u32,
    quality: u8,
    synthetic: bool,
) -> Result<Vec<Vec<u8>>, ClientError> {
    let n = n.max(1);
    if synthetic {
        return (0..n as u64)
            .map(|i| compress(&PatternSource::frame(w, h, i), w, h, quality))
            .collect();
    }
    let robot = SimRobot::new(Task::Stt, 0);
    let mut cam = robot.camera();
    let mut act = robot.actuator();
    let mut out = Vec::with_capacity(n);
    for i in 0..n {
        let img = cam
            .capture()?
            .ok_or_else(|| ClientError::Frame("the simulator gave no frame".into()))?;
        out.push(compress(&img, w, h, quality)?);
        // 0.1 s of the people walking and the robot turning slowly.
        for _ in 0..5 {
            act.send(&crate::client::Command {
                seq: i as u64,
                t: 0.0,
                v: 0.0,
                w: 0.3,
                dt: 0.02,
                stop: false,
                plan_frame: None,
            })?;
        }
    }
    Ok(out)
}

/// 1 µs .. 10 min at 3 significant digits.
fn histogram() -> Result<Histogram<u64>, ClientError> {
    Histogram::new_with_bounds(1, 600_000_000, 3)
        .map_err(|e| ClientError::Frame(format!("histogram: {e}")))
}

/// Error codes that refuse work for want of capacity (503) rather than
/// report a fault: counted apart from errors.
pub const REFUSAL_CODES: [&str; 3] = ["queue_full", "session_limit", "shutting_down"];

/// How long a robot keeps retrying a rate-limited session creation.
const CREATE_PATIENCE: Duration = Duration::from_secs(120);

/// `POST /v1/sessions` for robot `seed`, waiting out 429 (the per-address
/// creation rate: many robots behind one address) as `Retry-After` says.
/// A 503 is counted as refused, anything else as an error; both give `None`.
async fn open_session(
    http: &reqwest::Client,
    cfg: &BenchConfig,
    seed: u64,
    stats: &mut SessionStats,
) -> Option<String> {
    let url = format!("{}/v1/sessions", cfg.server.trim_end_matches('/'));
    let until = Instant::now() + CREATE_PATIENCE;
    loop {
        let mut req = http.post(&url).json(&CreateSessionRequest {
            instruction: cfg.instruction.clone(),
            seed: Some(seed),
            zero_noise: false,
        });
        if let Some(k) = &cfg.api_key {
            req = req.bearer_auth(k);
        }
        let resp = match req.send().await {
            Ok(r) => r,
            Err(e) => {
                tracing::warn!(error = %e, robot = seed, "cannot create a session");
                stats.errors += 1;
                return None;
            }
        };
        let status = resp.status().as_u16();
        let wait = resp
            .headers()
            .get("retry-after")
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.trim().parse::<u64>().ok())
            .unwrap_or(1);
        let body = resp.bytes().await.unwrap_or_default();
        match status {
            201 => match serde_json::from_slice::<CreateSessionReply>(&body) {
                Ok(r) => return Some(r.session_id),
                Err(e) => {
                    tracing::warn!(error = %e, robot = seed, "unreadable session reply");
                    stats.errors += 1;
                    return None;
                }
            },
            429 if Instant::now() < until => {
                stats.rate_limited += 1;
                tracing::debug!(robot = seed, wait, "session creation rate-limited; waiting");
                tokio::time::sleep(Duration::from_secs(wait.clamp(1, 10))).await;
            }
            503 => {
                stats.refused += 1;
                return None;
            }
            _ => {
                tracing::warn!(
                    status,
                    body = %String::from_utf8_lossy(&body),
                    robot = seed,
                    "cannot create a session"
                );
                stats.errors += 1;
                return None;
            }
        }
    }
}

struct Robot {
    stats: SessionStats,
    hist: Histogram<u64>,
    samples: Vec<(f64, f64)>,
    timing: crate::protocol::TimingMs,
}

async fn one_robot(cfg: &BenchConfig, k: usize, start: Instant, hist: Histogram<u64>) -> Robot {
    let mut r = Robot {
        stats: SessionStats::default(),
        hist,
        samples: Vec::new(),
        timing: Default::default(),
    };
    let key = cfg.api_key.as_deref();
    let http = reqwest::Client::new();
    let base = match ws_base(&cfg.server) {
        Ok(b) => b,
        Err(_) => {
            r.stats.errors += 1;
            return r;
        }
    };
    let id = match open_session(&http, cfg, k as u64, &mut r.stats).await {
        Some(id) => id,
        None => return r,
    };
    r.stats.session_id = id.clone();
    let mut ws = match connect_stream(&base, &id, key).await {
        Ok(ws) => ws,
        Err(e) => {
            let msg = match e {
                ConnectError::NotFound => "session not found".to_string(),
                ConnectError::Other(m) => m,
            };
            tracing::warn!(error = %msg, robot = k, "cannot open the stream");
            r.stats.errors += 1;
            return r;
        }
    };
    let period = Duration::from_secs_f64(1.0 / cfg.fps.max(0.01));
    // Robots start spread over one period, as independent robots would.
    let offset = period.mul_f64(k as f64 / cfg.sessions.max(1) as f64);
    let mut tick = tokio::time::interval_at(tokio::time::Instant::now() + offset, period);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let send_until = start + offset + cfg.duration;
    let mut inflight: VecDeque<Instant> = VecDeque::new();
    let mut i = k;
    let mut sending = true;
    let mut drain_deadline = send_until + cfg.drain;
    let mut timing_n = 0f64;
    loop {
        let now = Instant::now();
        if sending && now >= send_until {
            sending = false;
            drain_deadline = now + cfg.drain;
        }
        if !sending && (inflight.is_empty() || now >= drain_deadline) {
            break;
        }
        let sleep = tokio::time::sleep_until(drain_deadline.into());
        tokio::select! {
            _ = tick.tick(), if sending => {
                let frame = cfg.frames[i % cfg.frames.len()].clone();
                i += 1;
                if ws.send(Message::Binary(frame.into())).await.is_err() {
                    r.stats.errors += 1;
                    break;
                }
                r.stats.frames_sent += 1;
                inflight.push_back(Instant::now());
            }
            msg = ws.next() => {
                let text = match msg {
                    Some(Ok(Message::Text(t))) => t,
                    Some(Ok(Message::Close(_))) | Some(Err(_)) | None => {
                        r.stats.errors += 1;
                        break;
                    }
                    Some(Ok(_)) => continue,
                };
                let now = Instant::now();
                match parse_stream_message(text.as_str()) {
                    Ok(StreamMessage::Reply(rep)) => {
                        let dropped = rep.dropped_frames.unwrap_or(0);
                        r.stats.dropped_frames += dropped;
                        for _ in 0..dropped {
                            inflight.pop_front();
                        }
                        if let Some(sent) = inflight.pop_front() {
                            let us = now.duration_since(sent).as_micros() as u64;
                            let _ = r.hist.record(us.max(1));
                            r.samples.push((now.duration_since(start).as_secs_f64(), us as f64 / 1e3));
                        }
                        r.stats.replies += 1;
                        let t = &rep.timing_ms;
                        timing_n += 1.0;
                        let m = &mut r.timing;
                        m.decode += (t.decode - m.decode) / timing_n;
                        m.vision += (t.vision - m.vision) / timing_n;
                        m.llm += (t.llm - m.llm) / timing_n;
                        m.action += (t.action - m.action) / timing_n;
                        m.total += (t.total - m.total) / timing_n;
                    }
                    Ok(StreamMessage::Error(e)) => {
                        if REFUSAL_CODES.contains(&e.error.code.as_str()) {
                            r.stats.refused += 1;
                        } else {
                            tracing::warn!(code = %e.error.code, robot = k, "error reply");
                            r.stats.errors += 1;
                        }
                        let dropped = e.dropped_frames.unwrap_or(0);
                        r.stats.dropped_frames += dropped;
                        for _ in 0..=dropped {
                            inflight.pop_front();
                        }
                    }
                    Err(_) => r.stats.errors += 1,
                }
            }
            _ = sleep, if !sending => {}
        }
    }
    r.stats.unanswered = inflight.len() as u64;
    let _ = ws.close(None).await;
    let mut del = http.delete(format!(
        "{}/v1/sessions/{id}",
        cfg.server.trim_end_matches('/')
    ));
    if let Some(k) = key {
        del = del.bearer_auth(k);
    }
    let _ = del.send().await;
    r.stats.fps = r.stats.replies as f64 / cfg.duration.as_secs_f64().max(1e-9);
    r.stats.latency_ms = Latency::of(&r.hist);
    r
}

/// Runs `sessions` robots at once for `duration` and gathers their figures.
pub async fn run_bench(cfg: BenchConfig) -> Result<BenchReport, ClientError> {
    if cfg.frames.is_empty() {
        return Err(ClientError::Frame("no frames to send".into()));
    }
    let hists = (0..cfg.sessions)
        .map(|_| histogram())
        .collect::<Result<Vec<_>, _>>()?;
    let mut all = histogram()?;
    let start = Instant::now();
    let robots = futures_util::future::join_all(
        hists
            .into_iter()
            .enumerate()
            .map(|(k, h)| one_robot(&cfg, k, start, h)),
    )
    .await;
    let mut rep = BenchReport {
        sessions: cfg.sessions,
        fps_per_session: cfg.fps,
        duration_s: cfg.duration.as_secs_f64(),
        ..Default::default()
    };
    let mut n = 0.0;
    for (k, r) in robots.into_iter().enumerate() {
        let _ = all.add(&r.hist);
        rep.dropped_frames += r.stats.dropped_frames;
        rep.errors += r.stats.errors;
        rep.refused += r.stats.refused;
        rep.rate_limited += r.stats.rate_limited;
        let w = r.stats.replies as f64;
        if w > 0.0 {
            let m = &mut rep.server_ms;
            let t = &r.timing;
            let f = |acc: f64, x: f64| (acc * n + x * w) / (n + w);
            m.decode = f(m.decode, t.decode);
            m.vision = f(m.vision, t.vision);
            m.llm = f(m.llm, t.llm);
            m.action = f(m.action, t.action);
            m.total = f(m.total, t.total);
            n += w;
        }
        rep.samples
            .extend(r.samples.iter().map(|&(t, l)| (t, l, k)));
        rep.per_session.push(r.stats);
    }
    let replies: u64 = rep.per_session.iter().map(|s| s.replies).sum();
    rep.throughput_fps = replies as f64 / rep.duration_s.max(1e-9);
    rep.latency_ms = Latency::of(&all);
    Ok(rep)
}

/// A human-readable table of `rep`.
pub fn format_report(rep: &BenchReport) -> String {
    let mut s = format!(
        "{} sessions × {} fps for {:.1} s: throughput {:.2} frames/s, latency p50 {:.1} p90 {:.1} p99 {:.1} max {:.1} ms, dropped {}, errors {}\n\
         server mean ms: decode {:.1} vision {:.1} llm {:.1} action {:.1} total {:.1}\n\
         session                               sent  replies    fps    p50    p90    p99    max  dropped errors\n",
        rep.sessions, rep.fps_per_session, rep.duration_s, rep.throughput_fps,
        rep.latency_ms.p50, rep.latency_ms.p90, rep.latency_ms.p99, rep.latency_ms.max,
        rep.dropped_frames, rep.errors,
        rep.server_ms.decode, rep.server_ms.vision, rep.server_ms.llm, rep.server_ms.action, rep.server_ms.total,
    );
    for p in &rep.per_session {
        s += &format!(
            "{:<36} {:>5} {:>8} {:>6.2} {:>6.1} {:>6.1} {:>6.1} {:>6.1} {:>8} {:>6}\n",
            p.session_id,
            p.frames_sent,
            p.replies,
            p.fps,
            p.latency_ms.p50,
            p.latency_ms.p90,
            p.latency_ms.p99,
            p.latency_ms.max,
            p.dropped_frames,
            p.errors
        );
    }
    s
}

/// `trackvla bench` (and `--soak`, see [`soak`]).
pub fn bench_main(args: BenchArgs) -> anyhow::Result<()> {
    let soak = args.soak.soak;
    let sessions = args.sessions.unwrap_or(if soak { 8 } else { 1 });
    let fps = args.fps.unwrap_or(if soak { 3.0 } else { 10.0 });
    let duration = args.duration.unwrap_or(if soak { 600.0 } else { 10.0 });
    anyhow::ensure!(sessions > 0, "--sessions must be at least 1");
    anyhow::ensure!(
        fps > 0.0 && duration > 0.0,
        "--fps and --duration must be > 0"
    );
    let t = Instant::now();
    let frames = make_frames(
        args.frames,
        args.width,
        args.height,
        args.quality,
        args.synthetic,
    )?;
    tracing::info!(
        frames = frames.len(),
        bytes = frames.iter().map(|f| f.len()).sum::<usize>() / frames.len().max(1),
        secs = t.elapsed().as_secs_f64(),
        "frames ready"
    );
    let cfg = BenchConfig {
        server: args.server.clone(),
        api_key: args.api_key.clone(),
        sessions,
        fps,
        duration: Duration::from_secs_f64(duration),
        instruction: args.instruction.clone(),
        frames,
        drain: Duration::from_secs(10),
    };
    if soak {
        return soak::soak_main(cfg, &args.soak, args.json);
    }
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    let rep = rt.block_on(run_bench(cfg))?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&rep)?);
    } else {
        print!("{}", format_report(&rep));
    }
    if let Some(p) = &args.plot {
        plot_latency(&rep)
            .save(p)
            .map_err(|e| anyhow::anyhow!("writing {}: {e}", p.display()))?;
        eprintln!("wrote {}", p.display());
    }
    Ok(())
}
