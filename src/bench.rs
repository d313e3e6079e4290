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

use std::collections::VecDeque;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use futures_util::{SinkExt, StreamExt};
use hdrhistogram::Histogram;
use image::{Rgb, RgbImage};
use serde::{Deserialize, Serialize};
use tokio_tungstenite::tungstenite::Message;

use crate::client::{
    compress, connect_stream, create_session, parse_stream_message, ws_base, ClientError,
    CommandSink, ConnectError, FrameSource, PatternSource, SimRobot, StreamMessage,
};
use crate::sim::Task;

/// Flags of `trackvla bench`.
#[derive(clap::Args, Debug, Clone)]
pub struct BenchArgs {
    #[arg(long, default_value = "http://127.0.0.1:8080")]
    pub server: String,
    #[arg(long, env = "TRACKVLA_API_KEY", hide_env_values = true)]
    pub api_key: Option<String>,
    /// Robots emulated at once.
    #[arg(long, default_value_t = 1)]
    pub sessions: usize,
    /// Frames per second each robot sends.
    #[arg(long, default_value_t = 10.0)]
    pub fps: f64,
    /// Seconds of sending.
    #[arg(long, default_value_t = 10.0)]
    pub duration: f64,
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
    /// Error replies and failed sends/connections.
    pub errors: u64,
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
    let id = match create_session(&http, &cfg.server, key, &cfg.instruction, Some(k as u64)).await {
        Ok(id) => id,
        Err(e) => {
            tracing::warn!(error = %e, robot = k, "cannot create a session");
            r.stats.errors += 1;
            return r;
        }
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
                        tracing::warn!(code = %e.error.code, robot = k, "error reply");
                        r.stats.errors += 1;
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
    let _ = http
        .delete(format!(
            "{}/v1/sessions/{id}",
            cfg.server.trim_end_matches('/')
        ))
        .send()
        .await;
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

/// 3×5 bitmap digits (and `.`), one row per 3 bits, for axis labels.
fn glyph(c: char) -> Option<[u8; 5]> {
    Some(match c {
        '0' => [7, 5, 5, 5, 7],
        '1' => [2, 6, 2, 2, 7],
        '2' => [7, 1, 7, 4, 7],
        '3' => [7, 1, 7, 1, 7],
        '4' => [5, 5, 7, 1, 1],
        '5' => [7, 4, 7, 1, 7],
        '6' => [7, 4, 7, 5, 7],
        '7' => [7, 1, 1, 1, 1],
        '8' => [7, 5, 7, 5, 7],
        '9' => [7, 5, 7, 1, 7],
        '.' => [0, 0, 0, 0, 2],
        _ => return None,
    })
}

fn text(img: &mut RgbImage, x: i64, y: i64, s: &str, scale: i64, c: Rgb<u8>) {
    for (n, ch) in s.chars().enumerate() {
        let Some(g) = glyph(ch) else { continue };
        for (row, bits) in g.iter().enumerate() {
            for col in 0..3 {
                if bits & (4 >> col) != 0 {
                    for dy in 0..scale {
                        for dx in 0..scale {
                            put(
                                img,
                                x + (n as i64 * 4 + col) * scale + dx,
                                y + row as i64 * scale + dy,
                                c,
                            );
                        }
                    }
                }
            }
        }
    }
}

fn put(img: &mut RgbImage, x: i64, y: i64, c: Rgb<u8>) {
    if x >= 0 && y >= 0 && (x as u32) < img.width() && (y as u32) < img.height() {
        img.put_pixel(x as u32, y as u32, c);
    }
}

/// Latency (ms, y) over time (s, x), one colour per session, with the
/// overall p50 (green) and p99 (red) as horizontal lines and labelled ticks.
pub fn plot_latency(rep: &BenchReport) -> RgbImage {
    let (w, h) = (900i64, 500i64);
    let (l, r, t, b) = (60i64, 20i64, 20i64, 40i64);
    let mut img = RgbImage::from_pixel(w as u32, h as u32, Rgb([255, 255, 255]));
    let tmax = rep
        .samples
        .iter()
        .map(|s| s.0)
        .fold(rep.duration_s, f64::max)
        .max(1e-3);
    let lmax = (rep.latency_ms.max * 1.1).max(1.0);
    let px = |ts: f64| l + ((ts / tmax) * (w - l - r) as f64) as i64;
    let py = |ms: f64| h - b - ((ms / lmax) * (h - t - b) as f64) as i64;
    let grey = Rgb([200, 200, 200]);
    let black = Rgb([0, 0, 0]);
    for i in 0..=5 {
        let ms = lmax * i as f64 / 5.0;
        let y = py(ms);
        for x in l..(w - r) {
            put(&mut img, x, y, grey);
        }
        text(&mut img, 4, y - 5, &format!("{ms:.0}"), 2, black);
        let ts = tmax * i as f64 / 5.0;
        let x = px(ts);
        for y in t..(h - b) {
            put(&mut img, x, y, grey);
        }
        text(&mut img, x - 8, h - b + 8, &format!("{ts:.1}"), 2, black);
    }
    for (ms, c) in [
        (rep.latency_ms.p50, Rgb([0, 160, 0])),
        (rep.latency_ms.p99, Rgb([220, 0, 0])),
    ] {
        let y = py(ms);
        for x in l..(w - r) {
            put(&mut img, x, y, c);
        }
    }
    for &(ts, ms, k) in &rep.samples {
        let hue = ((k as f32 * 0.618_034) % 1.0) * 360.0;
        let [cr, cg, cb] = crate::sim::world::hsv_to_rgb(hue, 0.8, 0.8);
        let c = Rgb([(cr * 255.0) as u8, (cg * 255.0) as u8, (cb * 255.0) as u8]);
        let (x, y) = (px(ts), py(ms));
        for dy in -1..=1 {
            for dx in -1..=1 {
                put(&mut img, x + dx, y + dy, c);
            }
        }
    }
    img
}

/// `trackvla bench`.
pub fn bench_main(args: BenchArgs) -> anyhow::Result<()> {
    anyhow::ensure!(args.sessions > 0, "--sessions must be at least 1");
    anyhow::ensure!(
        args.fps > 0.0 && args.duration > 0.0,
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
        sessions: args.sessions,
        fps: args.fps,
        duration: Duration::from_secs_f64(args.duration),
        instruction: args.instruction.clone(),
        frames,
        drain: Duration::from_secs(10),
    };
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

/// Median per-stage wall times of one tracking step, milliseconds.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
pub struct StepMedians {
    pub repeat: usize,
    /// Decode of the current frame's file bytes + preprocessing.
    pub preprocess: f64,
    /// Vision tower + pooling of the current frame.
    pub vision: f64,
    /// Prompt, projector, embeddings and LLM prefill.
    pub llm: f64,
    /// Action head (DDIM steps) and best-anchor selection.
    pub action: f64,
    pub total: f64,
    pub threads: Option<usize>,
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    match v.len() {
        0 => 0.0,
        n if n % 2 == 1 => v[n / 2],
        n => 0.5 * (v[n / 2 - 1] + v[n / 2]),
    }
}

/// Times the tracking step of `trackvla track --repeat N` without process
/// start or loading: `repeat` times, decode + preprocess `current` (file
/// bytes), encode it, and run [`crate::model::TrackVla::track`] over
/// `history`; returns the median of each stage. Used by
/// `tools/compare_pytorch.py` to compare with PyTorch on the same machine.
pub fn time_track_step(
    model: &crate::model::TrackVla,
    history: &[crate::model::FrameTokens],
    current: &[u8],
    instruction: &str,
    noise: &crate::model::Noise,
    repeat: usize,
) -> crate::Result<StepMedians> {
    use crate::model::preprocess::{decode_image, ImageLimits};
    let ms = |t: Instant| t.elapsed().as_secs_f64() * 1e3;
    let (mut pre, mut vis, mut llm, mut act, mut tot) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for _ in 0..repeat {
        let t0 = Instant::now();
        let img = decode_image(current, ImageLimits::default())?;
        let px = model.preprocess(std::slice::from_ref(&img))?;
        pre.push(ms(t0));
        let t1 = Instant::now();
        let cur = model
            .encode_pixels(px)?
            .frames()?
            .pop()
            .ok_or_else(|| crate::Error::Invalid("no frame".into()))?;
        vis.push(ms(t1));
        let out = model.track(history, &cur, instruction, noise)?;
        llm.push(out.times.llm_ms);
        act.push(out.times.action_ms);
        tot.push(ms(t0));
    }
    Ok(StepMedians {
        repeat,
        preprocess: median(&mut pre),
        vision: median(&mut vis),
        llm: median(&mut llm),
        action: median(&mut act),
        total: median(&mut tot),
        threads: std::env::var("RAYON_NUM_THREADS")
            .ok()
            .and_then(|v| v.parse().ok()),
    })
}
