//! Prometheus metrics of the server (`GET /metrics`, text format 0.0.4):
//! requests by route and status, per-stage latency histograms, queue depth,
//! live sessions and frames dropped on WebSocket streams. Each server owns
//! its own [`Registry`], so tests running several servers don't mix counts.

use prometheus::{
    Encoder, HistogramOpts, HistogramVec, IntCounter, IntCounterVec, IntGauge, Opts, Registry,
    TextEncoder,
};

/// The stages timed for every tracking reply (and `total` for VQA too).
pub const STAGES: [&str; 5] = ["decode", "vision", "llm", "action", "total"];

/// All metrics of one server.
pub struct Metrics {
    registry: Registry,
    /// `trackvla_http_requests_total{route,status}`
    pub requests: IntCounterVec,
    /// `trackvla_http_request_duration_seconds{route}`
    pub request_seconds: HistogramVec,
    /// `trackvla_stage_seconds{stage}`: decode, vision, llm, action, total.
    pub stage_seconds: HistogramVec,
    /// `trackvla_queue_depth`: jobs waiting for an engine worker.
    pub queue_depth: IntGauge,
    /// `trackvla_jobs_running`: jobs an engine worker is running.
    pub jobs_running: IntGauge,
    /// `trackvla_sessions`: live sessions.
    pub sessions: IntGauge,
    /// `trackvla_dropped_frames_total`: WebSocket frames superseded by newer ones.
    pub dropped_frames: IntCounter,
    /// `trackvla_refusals_total{code}`: error replies and refused connections
    /// by error code (HTTP and WebSocket).
    pub refusals: IntCounterVec,
    /// `trackvla_connections`: open TCP connections.
    pub connections: IntGauge,
    /// `trackvla_jobs_skipped_total{reason}`: model jobs not run because
    /// their client had gone (`abandoned`) or their deadline had passed
    /// (`deadline`).
    pub jobs_skipped: IntCounterVec,
    /// `trackvla_store_seconds{op}`: shared session store round trips.
    pub store_seconds: HistogramVec,
    /// `trackvla_store_errors_total{op}`: store calls that failed.
    pub store_errors: IntCounterVec,
    /// `trackvla_store_degraded`: 1 while the store is unreachable or
    /// frames answered meanwhile are not yet written back.
    pub store_degraded: IntGauge,
    /// `trackvla_session_cache_total{result}`: frames and reads whose cached
    /// session was current (`hit`) or had to be (re)loaded (`miss`).
    pub session_cache: IntCounterVec,
    /// `trackvla_sessions_loaded_total`: sessions loaded from the store
    /// (first use here, or after another replica changed them).
    pub sessions_loaded: IntCounter,
    /// `trackvla_store_write_backs_total{result}`: sessions answered while
    /// the store was unreachable, written back (`ok`), refused because
    /// another replica changed them meanwhile (`conflict`), or retried later
    /// (`failed`).
    pub store_write_backs: IntCounterVec,
}

impl Metrics {
    pub fn new() -> prometheus::Result<Self> {
        let registry = Registry::new();
        let buckets = vec![
            0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0,
        ];
        let requests = IntCounterVec::new(
            Opts::new(
                "trackvla_http_requests_total",
                "HTTP requests by route and status",
            ),
            &["route", "status"],
        )?;
        let request_seconds = HistogramVec::new(
            HistogramOpts::new(
                "trackvla_http_request_duration_seconds",
                "HTTP request latency by route",
            )
            .buckets(buckets.clone()),
            &["route"],
        )?;
        let stage_seconds = HistogramVec::new(
            HistogramOpts::new(
                "trackvla_stage_seconds",
                "Latency of each model stage per reply (decode, vision, llm, action, total)",
            )
            .buckets(buckets),
            &["stage"],
        )?;
        let queue_depth = IntGauge::new("trackvla_queue_depth", "Jobs waiting for a model worker")?;
        let jobs_running =
            IntGauge::new("trackvla_jobs_running", "Jobs a model worker is running")?;
        let sessions = IntGauge::new("trackvla_sessions", "Live tracking sessions")?;
        let dropped_frames = IntCounter::new(
            "trackvla_dropped_frames_total",
            "WebSocket frames dropped because a newer frame arrived first",
        )?;
        let refusals = IntCounterVec::new(
            Opts::new(
                "trackvla_refusals_total",
                "Error replies and refused connections by error code",
            ),
            &["code"],
        )?;
        let connections = IntGauge::new("trackvla_connections", "Open TCP connections")?;
        let jobs_skipped = IntCounterVec::new(
            Opts::new(
                "trackvla_jobs_skipped_total",
                "Model jobs not run: client gone (abandoned) or deadline passed (deadline)",
            ),
            &["reason"],
        )?;
        let store_seconds = HistogramVec::new(
            HistogramOpts::new(
                "trackvla_store_seconds",
                "Shared session store round trips by operation",
            )
            .buckets(vec![
                0.0001, 0.00025, 0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5,
                1.0,
            ]),
            &["op"],
        )?;
        let store_errors = IntCounterVec::new(
            Opts::new(
                "trackvla_store_errors_total",
                "Shared session store calls that failed, by operation",
            ),
            &["op"],
        )?;
        let store_degraded = IntGauge::new(
            "trackvla_store_degraded",
            "1 while the session store is unreachable or write-backs are pending",
        )?;
        let session_cache = IntCounterVec::new(
            Opts::new(
                "trackvla_session_cache_total",
                "Uses of a cached session: current (hit) or (re)loaded from the store (miss)",
            ),
            &["result"],
        )?;
        let sessions_loaded = IntCounter::new(
            "trackvla_sessions_loaded_total",
            "Sessions loaded from the shared store",
        )?;
        let store_write_backs = IntCounterVec::new(
            Opts::new(
                "trackvla_store_write_backs_total",
                "Sessions answered while the store was unreachable, written back (ok), refused (conflict) or retried (failed)",
            ),
            &["result"],
        )?;
        for r in ["hit", "miss"] {
            let _ = session_cache.with_label_values(&[r]);
        }
        for r in ["ok", "conflict", "failed"] {
            let _ = store_write_backs.with_label_values(&[r]);
        }
        registry.register(Box::new(store_seconds.clone()))?;
        registry.register(Box::new(store_errors.clone()))?;
        registry.register(Box::new(store_degraded.clone()))?;
        registry.register(Box::new(session_cache.clone()))?;
        registry.register(Box::new(sessions_loaded.clone()))?;
        registry.register(Box::new(store_write_backs.clone()))?;
        registry.register(Box::new(jobs_skipped.clone()))?;
        for r in ["abandoned", "deadline"] {
            let _ = jobs_skipped.with_label_values(&[r]);
        }
        registry.register(Box::new(refusals.clone()))?;
        registry.register(Box::new(connections.clone()))?;
        registry.register(Box::new(requests.clone()))?;
        registry.register(Box::new(request_seconds.clone()))?;
        registry.register(Box::new(stage_seconds.clone()))?;
        registry.register(Box::new(queue_depth.clone()))?;
        registry.register(Box::new(jobs_running.clone()))?;
        registry.register(Box::new(sessions.clone()))?;
        registry.register(Box::new(dropped_frames.clone()))?;
        for s in STAGES {
            // Make every stage appear from the first scrape.
            let _ = stage_seconds.with_label_values(&[s]);
        }
        Ok(Self {
            registry,
            requests,
            request_seconds,
            stage_seconds,
            queue_depth,
            jobs_running,
            sessions,
            dropped_frames,
            refusals,
            connections,
            jobs_skipped,
            store_seconds,
            store_errors,
            store_degraded,
            session_cache,
            sessions_loaded,
            store_write_backs,
        })
    }

    /// Raises the skipped-job counters to the engine's totals.
    pub fn set_jobs_skipped(&self, abandoned: u64, deadline: u64) {
        for (reason, total) in [("abandoned", abandoned), ("deadline", deadline)] {
            let c = self.jobs_skipped.with_label_values(&[reason]);
            c.inc_by(total.saturating_sub(c.get()));
        }
    }

    /// Counts one refusal with error `code`.
    pub fn refused(&self, code: &str) {
        self.refusals.with_label_values(&[code]).inc();
    }

    /// Records one stage's duration in milliseconds.
    pub fn observe_ms(&self, stage: &str, ms: f64) {
        self.stage_seconds
            .with_label_values(&[stage])
            .observe(ms / 1e3);
    }

    /// The text exposition of every metric.
    pub fn render(&self) -> Result<String, String> {
        let mut buf = Vec::new();
        TextEncoder::new()
            .encode(&self.registry.gather(), &mut buf)
            .map_err(|e| e.to_string())?;
        String::from_utf8(buf).map_err(|e| e.to_string())
    }
}
