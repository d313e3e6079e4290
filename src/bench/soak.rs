//! `trackvla bench --soak`: the good robots of [`super::run_bench`] for a long
//! run (default 8 robots × 3 FPS for 600 s) with a stream of hostile requests
//! beside them ([`super::hostile`]), the server's memory sampled
//! ([`super::rss`]), then optionally a phase over capacity
//! (`--overload-secs`) where dropped frames and 503 refusals are counted
//! apart from errors.
//!
//! The verdict gates: it fails on any good-traffic error, any attack
//! answered otherwise than its limit promises, or any overload error that is
//! not a drop or a 503. Memory growth (last-minute max over first-minute
//! max, target ≤ 1.10) is reported, not gated: a short run's figure is noise.

use std::sync::Arc;
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

use super::hostile::{
    run_hostile, AttackKind, HostileConfig, HostileReport, Payloads, Tally, Target,
};
use super::rss::{summarize, RssSummary, Sampler};
use super::{open_session, run_bench, BenchConfig, BenchReport, Latency, SessionStats};
use crate::client::ClientError;

/// Errors of a soak run.
#[derive(Debug, thiserror::Error)]
pub enum SoakError {
    #[error("{0}")]
    Client(#[from] ClientError),
    #[error("soak settings: {0}")]
    Config(String),
    #[error("building the attack bodies: {0}")]
    Payload(String),
    #[error("server memory (pid {pid}): {message}")]
    Rss { pid: u32, message: String },
    #[error("the soak's own session: {0}")]
    Session(String),
}

/// The soak flags of `trackvla bench`.
#[derive(clap::Args, Debug, Clone)]
pub struct SoakArgs {
    /// Soak: good robots plus hostile requests for --duration, the server's
    /// memory sampled, then an optional overload phase; exits non-zero on a
    /// good error or an unexpected answer to an attack.
    #[arg(long)]
    pub soak: bool,
    /// Hostile requests started per second (soak).
    #[arg(long, default_value_t = 2.0)]
    pub hostile_per_sec: f64,
    /// The server's header timeout, seconds (`serve --header-timeout-secs`):
    /// half-sent headers must be cut off within it + 2 s.
    #[arg(long, default_value_t = 10.0)]
    pub header_timeout: f64,
    /// PID of the server, to sample its VmRSS every second (same machine).
    #[arg(long)]
    pub server_pid: Option<u32>,
    /// Seconds of the overload phase after the soak (0 = none).
    #[arg(long, default_value_t = 0.0)]
    pub overload_secs: f64,
    /// Robots of the overload phase.
    #[arg(long, default_value_t = 24)]
    pub overload_sessions: usize,
    /// Frames per second per robot in the overload phase.
    #[arg(long, default_value_t = 10.0)]
    pub overload_fps: f64,
    /// Most 1-byte messages one WebSocket flood sends before reading.
    #[arg(long, default_value_t = 50_000)]
    pub flood_max: u64,
    /// Most half-sent-headers connections open at once.
    #[arg(long, default_value_t = 3)]
    pub max_half_open: usize,
    /// Leave an attack kind out of the mix (repeatable, or comma-separated),
    /// e.g. while a known fault is being fixed.
    #[arg(long, value_enum, value_delimiter = ',')]
    pub skip_attack: Vec<AttackKind>,
}

/// Settings of [`run_soak`].
#[derive(Debug, Clone)]
pub struct SoakConfig {
    /// The good robots (their `duration` is the soak's).
    pub good: BenchConfig,
    pub hostile_per_sec: f64,
    pub header_timeout: Duration,
    pub server_pid: Option<u32>,
    /// Robots, FPS and length of the overload phase; `None` = none.
    pub overload: Option<(usize, f64, Duration)>,
    pub flood_max: u64,
    pub max_half_open: usize,
    /// Attack kinds left out of the mix.
    pub skip: Vec<AttackKind>,
    /// Time between progress lines.
    pub progress_every: Duration,
}

/// The good traffic in short.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
pub struct GoodSummary {
    pub sessions: usize,
    pub fps_target: f64,
    pub duration_s: f64,
    pub frames_sent: u64,
    pub answered: u64,
    pub errors: u64,
    pub dropped_frames: u64,
    pub refused: u64,
    pub unanswered: u64,
    pub latency_ms: Latency,
    /// Answered frames per second, per robot.
    pub fps_per_robot: Vec<f64>,
    pub min_robot_fps: f64,
}

impl GoodSummary {
    fn of(r: &BenchReport) -> Self {
        let sum = |f: fn(&SessionStats) -> u64| r.per_session.iter().map(f).sum();
        let fps: Vec<f64> = r.per_session.iter().map(|s| s.fps).collect();
        Self {
            sessions: r.sessions,
            fps_target: r.fps_per_session,
            duration_s: r.duration_s,
            frames_sent: sum(|s| s.frames_sent),
            answered: sum(|s| s.replies),
            errors: r.errors,
            dropped_frames: r.dropped_frames,
            refused: r.refused,
            unanswered: sum(|s| s.unanswered),
            latency_ms: r.latency_ms.clone(),
            min_robot_fps: fps.iter().copied().reduce(f64::min).unwrap_or(0.0),
            fps_per_robot: fps,
        }
    }
}

/// The overload phase.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
pub struct OverloadReport {
    #[serde(flatten)]
    pub traffic: GoodSummary,
    pub throughput_fps: f64,
    /// 429s of session creation, waited out.
    pub rate_limited: u64,
    /// Largest server RSS during the phase, MiB (with `--server-pid`).
    pub rss_max_mib: Option<f64>,
}

/// Everything a soak measured, and its verdict.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
pub struct SoakReport {
    pub good: GoodSummary,
    pub hostile: HostileReport,
    /// Server memory over the soak phase (with `--server-pid`).
    pub rss: Option<RssSummary>,
    pub overload: Option<OverloadReport>,
    /// The full figures of the good robots (per session, server stage times).
    pub good_detail: BenchReport,
    pub passed: bool,
    /// Why the verdict failed, one line each.
    pub failures: Vec<String>,
}

impl SoakReport {
    /// Fills `passed` and `failures` from the figures.
    pub fn judge(&mut self) {
        let mut f = Vec::new();
        if self.good.errors > 0 {
            f.push(format!("{} good-traffic errors", self.good.errors));
        }
        if self.hostile.unexpected > 0 {
            let kinds: Vec<String> = self
                .hostile
                .per_kind
                .iter()
                .filter(|k| k.unexpected > 0)
                .map(|k| format!("{} ×{}", k.kind, k.unexpected))
                .collect();
            f.push(format!(
                "{} unexpected answers to attacks ({})",
                self.hostile.unexpected,
                kinds.join(", ")
            ));
        }
        if let Some(o) = &self.overload {
            if o.traffic.errors > 0 {
                f.push(format!(
                    "{} overload errors (besides drops and 503s)",
                    o.traffic.errors
                ));
            }
        }
        self.passed = f.is_empty();
        self.failures = f;
    }
}

/// Creates the mix's own session (retrying the creation rate like a robot).
async fn hostile_session(cfg: &BenchConfig) -> Result<String, SoakError> {
    let http = reqwest::Client::new();
    let mut stats = SessionStats::default();
    open_session(&http, cfg, u64::MAX, &mut stats)
        .await
        .ok_or_else(|| {
            SoakError::Session(format!(
                "cannot create it on {} (errors {}, refused {})",
                cfg.server, stats.errors, stats.refused
            ))
        })
}

async fn delete_session(cfg: &BenchConfig, id: &str) {
    let mut del = reqwest::Client::new().delete(format!(
        "{}/v1/sessions/{id}",
        cfg.server.trim_end_matches('/')
    ));
    if let Some(k) = &cfg.api_key {
        del = del.bearer_auth(k);
    }
    let _ = del.send().await;
}

/// Runs the soak phase (good robots and hostile mix at once, memory
/// sampled), then the overload phase if configured, and judges the run.
pub async fn run_soak(cfg: SoakConfig) -> Result<SoakReport, SoakError> {
    if cfg.good.frames.is_empty() {
        return Err(SoakError::Config("no frames to send".into()));
    }
    if cfg.hostile_per_sec.is_nan() || cfg.hostile_per_sec <= 0.0 {
        return Err(SoakError::Config("--hostile-per-sec must be > 0".into()));
    }
    let t = Instant::now();
    let payloads = tokio::task::spawn_blocking(Payloads::build)
        .await
        .map_err(|e| SoakError::Payload(e.to_string()))??;
    tracing::info!(
        secs = t.elapsed().as_secs_f64(),
        huge_png16_bytes = payloads.huge_png16.len(),
        "attack bodies ready"
    );
    let session = hostile_session(&cfg.good).await?;
    let target = Arc::new(Target::new(
        &cfg.good.server,
        cfg.good.api_key.clone(),
        session.clone(),
        cfg.header_timeout,
        cfg.flood_max,
    )?);
    let start = Instant::now();
    let sampler = cfg
        .server_pid
        .map(|pid| Sampler::spawn(pid, Duration::from_secs(1), start));
    let tally = Arc::new(Tally::default());
    let hostile_cfg = HostileConfig {
        per_sec: cfg.hostile_per_sec,
        duration: cfg.good.duration,
        max_half_open: cfg.max_half_open,
        max_in_flight: 64,
        skip: cfg.skip.clone(),
    };
    let soak_secs = cfg.good.duration.as_secs_f64();
    tracing::info!(
        sessions = cfg.good.sessions,
        fps = cfg.good.fps,
        secs = soak_secs,
        hostile_per_sec = cfg.hostile_per_sec,
        "soak started"
    );
    let progress = async {
        let mut tick = tokio::time::interval(cfg.progress_every);
        tick.tick().await;
        loop {
            tick.tick().await;
            let (sent, unexpected) = tally.totals();
            let rss_mib = sampler
                .as_ref()
                .and_then(|s| s.last())
                .map(|(_, k)| (k as f64 / 1024.0).round());
            tracing::info!(
                elapsed_s = start.elapsed().as_secs(),
                of_s = soak_secs as u64,
                hostile_sent = sent,
                hostile_unexpected = unexpected,
                ?rss_mib,
                "soak running"
            );
        }
    };
    let (good, hostile) = {
        let work = async {
            tokio::join!(
                run_bench(cfg.good.clone()),
                run_hostile(
                    hostile_cfg,
                    target.clone(),
                    Arc::new(payloads),
                    tally.clone()
                )
            )
        };
        tokio::pin!(work);
        tokio::select! {
            r = &mut work => r,
            _ = progress => unreachable!("the progress loop never ends"),
        }
    };
    let good = good?;
    let soak_end = start.elapsed().as_secs_f64();
    let rss = sampler
        .as_ref()
        .and_then(|s| summarize(&s.samples(), 0.0, soak_end, 60.0));
    let overload = match cfg.overload {
        Some((sessions, fps, duration)) => {
            tracing::info!(
                sessions,
                fps,
                secs = duration.as_secs_f64(),
                "overload phase"
            );
            let rep = run_bench(BenchConfig {
                sessions,
                fps,
                duration,
                ..cfg.good.clone()
            })
            .await?;
            let end = start.elapsed().as_secs_f64();
            let rss_max_mib = sampler.as_ref().and_then(|s| {
                s.samples()
                    .iter()
                    .filter(|&&(t, _)| t >= soak_end && t <= end)
                    .map(|&(_, k)| k as f64 / 1024.0)
                    .reduce(f64::max)
            });
            Some(OverloadReport {
                traffic: GoodSummary::of(&rep),
                throughput_fps: rep.throughput_fps,
                rate_limited: rep.rate_limited,
                rss_max_mib,
            })
        }
        None => None,
    };
    if let Some(s) = sampler {
        s.stop();
    }
    delete_session(&cfg.good, &session).await;
    let mut report = SoakReport {
        good: GoodSummary::of(&good),
        hostile,
        rss,
        overload,
        good_detail: good,
        ..Default::default()
    };
    report.judge();
    Ok(report)
}

/// The report as text.
pub fn format_soak_report(r: &SoakReport) -> String {
    let g = &r.good;
    let mut s = format!(
        "good: {} robots × {} fps for {:.0} s: sent {} answered {} errors {} dropped {} refused {} unanswered {}\n\
         good latency ms: p50 {:.1} p99 {:.1} max {:.1}; fps per robot min {:.2}: {}\n",
        g.sessions,
        g.fps_target,
        g.duration_s,
        g.frames_sent,
        g.answered,
        g.errors,
        g.dropped_frames,
        g.refused,
        g.unanswered,
        g.latency_ms.p50,
        g.latency_ms.p99,
        g.latency_ms.max,
        g.min_robot_fps,
        g.fps_per_robot
            .iter()
            .map(|f| format!("{f:.2}"))
            .collect::<Vec<_>>()
            .join(" "),
    );
    let h = &r.hostile;
    s += &format!(
        "hostile: {}/s: sent {} expected {} unexpected {} skipped {}{}\n\
         kind                 must get                sent expected unexpected  429s   max ms  example of unexpected\n",
        h.per_sec,
        h.sent,
        h.expected,
        h.unexpected,
        h.skipped,
        if h.left_out.is_empty() {
            String::new()
        } else {
            format!(" (left out: {})", h.left_out.join(", "))
        }
    );
    for k in &h.per_kind {
        s += &format!(
            "{:<20} {:<22} {:>5} {:>8} {:>10} {:>5} {:>8.0}  {}\n",
            k.kind,
            k.expected_answer,
            k.sent,
            k.expected,
            k.unexpected,
            k.rate_limited,
            k.max_ms,
            k.example_unexpected.as_deref().unwrap_or("")
        );
    }
    match &r.rss {
        Some(m) => {
            s += &format!(
                "server RSS: first {:.0} s max {:.1} MiB, last {:.0} s max {:.1} MiB, ratio {:.3} ({}), overall max {:.1} MiB, {} samples\n",
                m.window_s,
                m.first_window_max_mib,
                m.window_s,
                m.last_window_max_mib,
                m.ratio,
                if m.within_target { "within 10 %" } else { "over 10 %" },
                m.max_mib,
                m.samples
            )
        }
        None => s += "server RSS: not sampled (no --server-pid)\n",
    }
    if let Some(o) = &r.overload {
        let t = &o.traffic;
        s += &format!(
            "overload: {} robots × {} fps for {:.0} s: sent {} answered {} ({:.2} frames/s) dropped {} refused(503) {} errors {} unanswered {} 429s {}; latency ms p50 {:.1} p99 {:.1}{}\n",
            t.sessions,
            t.fps_target,
            t.duration_s,
            t.frames_sent,
            t.answered,
            o.throughput_fps,
            t.dropped_frames,
            t.refused,
            t.errors,
            t.unanswered,
            o.rate_limited,
            t.latency_ms.p50,
            t.latency_ms.p99,
            o.rss_max_mib
                .map(|m| format!("; RSS max {m:.1} MiB"))
                .unwrap_or_default()
        );
    }
    if r.passed {
        s += "verdict: PASS\n";
    } else {
        s += &format!("verdict: FAIL: {}\n", r.failures.join("; "));
    }
    s
}

/// `trackvla bench --soak` with the frames ready: runs, prints, and fails
/// (non-zero exit) when the verdict does.
pub fn soak_main(good: BenchConfig, args: &SoakArgs, json: bool) -> anyhow::Result<()> {
    anyhow::ensure!(args.hostile_per_sec > 0.0, "--hostile-per-sec must be > 0");
    anyhow::ensure!(
        args.header_timeout > 0.0 && args.overload_secs >= 0.0,
        "--header-timeout must be > 0 and --overload-secs >= 0"
    );
    let overload = (args.overload_secs > 0.0).then(|| {
        (
            args.overload_sessions.max(1),
            args.overload_fps,
            Duration::from_secs_f64(args.overload_secs),
        )
    });
    let cfg = SoakConfig {
        good,
        hostile_per_sec: args.hostile_per_sec,
        header_timeout: Duration::from_secs_f64(args.header_timeout),
        server_pid: args.server_pid,
        overload,
        flood_max: args.flood_max,
        max_half_open: args.max_half_open,
        skip: args.skip_attack.clone(),
        progress_every: Duration::from_secs(30),
    };
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    let rep = rt.block_on(run_soak(cfg))?;
    if json {
        println!("{}", serde_json::to_string_pretty(&rep)?);
    } else {
        print!("{}", format_soak_report(&rep));
    }
    anyhow::ensure!(rep.passed, "soak failed: {}", rep.failures.join("; "));
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bench::hostile::AttackStats;

    #[test]
    fn the_verdict_fails_on_errors_and_unexpected_answers() {
        let mut r = SoakReport::default();
        r.judge();
        assert!(r.passed, "{:?}", r.failures);
        r.hostile.unexpected = 2;
        r.hostile.per_kind.push(AttackStats {
            kind: "foreign_origin".into(),
            unexpected: 2,
            ..Default::default()
        });
        r.good.errors = 1;
        r.judge();
        assert!(!r.passed);
        assert_eq!(r.failures.len(), 2, "{:?}", r.failures);
        assert!(r.failures[1].contains("foreign_origin ×2"));
        assert!(format_soak_report(&r).contains("verdict: FAIL"));
        // Drops and 503s of the overload phase are not errors.
        let mut r = SoakReport {
            overload: Some(OverloadReport {
                traffic: GoodSummary {
                    dropped_frames: 40,
                    refused: 3,
                    ..Default::default()
                },
                ..Default::default()
            }),
            ..Default::default()
        };
        r.judge();
        assert!(r.passed);
    }
}
