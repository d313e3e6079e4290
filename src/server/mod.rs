//! The inference server (SPEC §4): HTTP + WebSocket over axum.
//!
//! # Layout
//! - [`ServerConfig`] / [`AppState`]: checked settings and what every handler
//!   shares (engine, sessions, metrics).
//! - [`app`]: the `Router` (kept apart from `main` so tests drive it on port 0).
//! - [`run`]: serves a listener until a shutdown future resolves, then
//!   finishes work in flight (HTTP requests, WebSocket frames, queued jobs).
//! - [`routes`]: the handlers; [`ws`]: the WebSocket stream, generic over
//!   `Sink`/`Stream`; [`frames`]: the frame pipeline both share;
//!   [`error`]: [`ApiError`]; [`metrics`]: Prometheus; [`rate`]: per-client
//!   rate limits; [`overlay`]: waypoints drawn into frames; [`cli`]:
//!   `trackvla serve`. The accept loop (connection cap, header timeout,
//!   drain) and the request guards (key, origin, body size, timeouts) are
//!   private modules.
//!
//! The model runs on [`crate::engine`] threads; sessions live in
//! [`crate::session`]. See `docs/SERVER.md` for the wire format.

pub mod cli;
pub(crate) mod conn;
pub mod error;
pub mod frames;
pub mod metrics;
mod middleware;
pub mod overlay;
pub mod rate;
pub mod routes;
pub(crate) mod sync;
pub mod ws;

use std::future::Future;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use axum::extract::DefaultBodyLimit;
use axum::routing::{get, post};
use axum::Router;
use tokio::net::TcpListener;
use tokio::sync::{watch, OwnedSemaphorePermit, Semaphore};

use crate::engine::{Engine, EngineConfig, EngineError};
use crate::model::preprocess::ImageLimits;
use crate::model::TrackVla;
use crate::session::SessionStore;
pub use error::ApiError;
use metrics::Metrics;
pub use rate::Rate;
use rate::RateLimiter;

/// Checked server settings (flags and env resolved in [`cli`]). Every limit
/// and timeout is listed with its flag and the status it answers in
/// `docs/SERVER.md`.
#[derive(Debug, Clone)]
pub struct ServerConfig {
    /// With a key, every `/v1` route needs `Authorization: Bearer KEY`.
    pub api_key: Option<String>,
    /// Browser origins allowed on `/v1` routes and WebSocket upgrades; a
    /// request carrying any other `Origin` is refused (403). Requests without
    /// an `Origin` (robots, curl) are not affected. `*` allows every origin.
    pub allowed_origins: Vec<String>,
    /// Largest request body (a frame, a multipart upload, a JSON body); 413 above.
    pub max_body_bytes: usize,
    /// Accepted frame sizes, checked before decoding pixels; 400 outside.
    pub image_limits: ImageLimits,
    /// Requests decoding frames at once (the rest wait their turn).
    pub max_decodes: usize,
    /// Idle time after which a session expires.
    pub session_ttl: Duration,
    /// Most live sessions; see [`crate::session`] for what happens at the cap.
    pub max_sessions: usize,
    /// Frames of one session in flight at once (one running, the rest
    /// waiting); one more is refused at once (503 `session_busy`).
    pub max_queued_frames: usize,
    /// Most frames in one stateless `/v1/track` or `/v1/vqa` request.
    pub max_request_frames: usize,
    /// Open TCP connections; one more is answered 503 and closed.
    pub max_connections: usize,
    /// Time a client has to send a request's headers.
    pub header_timeout: Duration,
    /// Longest pause between two pieces of a request body.
    pub body_timeout: Duration,
    /// Longest a request may take, body read and model work included.
    pub request_timeout: Duration,
    /// After a shutdown signal, how long work in flight may take to finish.
    pub drain_timeout: Duration,
    /// A WebSocket stream is pinged this often.
    pub ws_ping_interval: Duration,
    /// A WebSocket stream with no message (pongs included) for this long is closed.
    pub ws_idle_timeout: Duration,
    /// Error replies a WebSocket stream may have unsent; one more closes it (1008).
    pub ws_max_pending_errors: usize,
    /// Session creations per client address.
    pub session_rate: Rate,
    /// Failed authentications per client address; beyond it, 429.
    pub auth_failure_rate: Rate,
    /// Reverse proxies whose `X-Forwarded-For` names the client for the
    /// per-address rate limits (a balancer in front of the fleet).
    pub trusted_proxies: Vec<std::net::IpAddr>,
    /// The fleet's shared session store; `None`: sessions live in this
    /// process only.
    pub store: Option<crate::store::StoreConfig>,
    /// This replica's name, sent as `X-Trackvla-Replica` on every response
    /// (empty: no header).
    pub replica_id: String,
    pub engine: EngineConfig,
}

impl Default for ServerConfig {
    fn default() -> Self {
        Self {
            api_key: None,
            allowed_origins: Vec::new(),
            max_body_bytes: 8 * 1024 * 1024,
            image_limits: ImageLimits::default(),
            max_decodes: std::thread::available_parallelism().map_or(2, |n| n.get()),
            session_ttl: Duration::from_secs(300),
            max_sessions: 64,
            max_queued_frames: 2,
            max_request_frames: 64,
            max_connections: 256,
            header_timeout: Duration::from_secs(10),
            body_timeout: Duration::from_secs(10),
            request_timeout: Duration::from_secs(60),
            drain_timeout: Duration::from_secs(30),
            ws_ping_interval: Duration::from_secs(10),
            ws_idle_timeout: Duration::from_secs(30),
            ws_max_pending_errors: 16,
            session_rate: Rate {
                per_minute: 60,
                burst: 20,
            },
            auth_failure_rate: Rate {
                per_minute: 10,
                burst: 10,
            },
            trusted_proxies: Vec::new(),
            store: None,
            replica_id: String::new(),
            engine: EngineConfig::default(),
        }
    }
}

struct Shared {
    config: ServerConfig,
    engine: Engine,
    sessions: SessionStore,
    metrics: Metrics,
    /// Permits for frame decoding (`max_decodes`), held by the blocking task
    /// that decodes (so a client that goes away does not free its permit
    /// while its frames are still being decoded).
    decode_gate: Arc<Semaphore>,
    session_rate: RateLimiter,
    auth_failures: RateLimiter,
    /// Mean model time per job (ms, as f64 bits): an exponential average of
    /// the last jobs, for `Retry-After` when the queue is full.
    job_ms: AtomicU64,
    /// Flips to `true` when shutdown begins; WebSocket streams watch it.
    shutdown_tx: watch::Sender<bool>,
    /// Open WebSocket streams; [`run`] waits for them to finish.
    streams: AtomicUsize,
    started: Instant,
    /// The link to the shared session store, when there is one.
    fleet: Option<sync::Fleet>,
}

/// Counts an open stream until dropped.
pub struct StreamGuard(AppState);

impl Drop for StreamGuard {
    fn drop(&mut self) {
        self.0.inner.streams.fetch_sub(1, Ordering::SeqCst);
    }
}

/// What every handler shares; cheap to clone.
#[derive(Clone)]
pub struct AppState {
    inner: Arc<Shared>,
}

impl AppState {
    /// Starts the engine threads for `model`.
    pub fn new(model: Arc<TrackVla>, config: ServerConfig) -> anyhow::Result<Self> {
        let engine = Engine::start(model, config.engine)?;
        let metrics = Metrics::new()?;
        let mut sessions = SessionStore::new(config.session_ttl, config.max_sessions);
        sessions.max_queued_frames = config.max_queued_frames.max(1);
        let (shutdown_tx, _) = watch::channel(false);
        let fleet = match &config.store {
            Some(c) => Some(sync::Fleet::new(crate::store::Store::connect(c.clone())?)),
            None => None,
        };
        Ok(Self {
            inner: Arc::new(Shared {
                decode_gate: Arc::new(Semaphore::new(config.max_decodes.max(1))),
                session_rate: RateLimiter::new(config.session_rate),
                auth_failures: RateLimiter::new(config.auth_failure_rate),
                job_ms: AtomicU64::new(0f64.to_bits()),
                config,
                engine,
                sessions,
                metrics,
                shutdown_tx,
                streams: AtomicUsize::new(0),
                started: Instant::now(),
                fleet,
            }),
        })
    }
    pub fn config(&self) -> &ServerConfig {
        &self.inner.config
    }
    pub fn engine(&self) -> &Engine {
        &self.inner.engine
    }
    pub fn sessions(&self) -> &SessionStore {
        &self.inner.sessions
    }
    pub fn metrics(&self) -> &Metrics {
        &self.inner.metrics
    }
    pub(crate) fn fleet(&self) -> Option<&sync::Fleet> {
        self.inner.fleet.as_ref()
    }
    /// Why this replica cannot serve every session as usual (the shared
    /// store is unreachable, or write-backs are pending); `None` when it can.
    pub fn degraded(&self) -> Option<String> {
        self.fleet().and_then(sync::Fleet::degraded)
    }
    /// Waits for a decode permit (`--max-decodes`); move it into the task
    /// that decodes.
    pub(crate) async fn decode_permit(&self) -> Result<OwnedSemaphorePermit, ApiError> {
        self.inner
            .decode_gate
            .clone()
            .acquire_owned()
            .await
            .map_err(|_| ApiError::shutting_down())
    }
    pub(crate) fn session_rate(&self) -> &RateLimiter {
        &self.inner.session_rate
    }
    pub(crate) fn auth_failures(&self) -> &RateLimiter {
        &self.inner.auth_failures
    }
    /// Records how long one job took on the model (per job of its batch).
    pub(crate) fn record_job_ms(&self, ms: f64) {
        let old = f64::from_bits(self.inner.job_ms.load(Ordering::Relaxed));
        let new = if old == 0.0 { ms } else { 0.8 * old + 0.2 * ms };
        self.inner.job_ms.store(new.to_bits(), Ordering::Relaxed);
    }
    /// Seconds until the model queue has drained enough to take a job: the
    /// jobs waiting and running times the mean job time, over the workers;
    /// never below 1.
    pub fn queue_wait_secs(&self) -> u64 {
        let e = self.engine();
        let job_s = f64::from_bits(self.inner.job_ms.load(Ordering::Relaxed)) / 1e3;
        let ahead = (e.queue_depth() + e.running()) as f64;
        let workers = e.config().workers.max(1) as f64;
        (ahead * job_s / workers).ceil().max(1.0) as u64
    }
    /// A full queue refused at once (503 `queue_full`), before any decoding.
    pub(crate) fn check_queue_room(&self) -> Result<(), ApiError> {
        let e = self.engine();
        if e.queue_depth() >= e.config().queue_capacity {
            return Err(self.engine_error(EngineError::Busy {
                capacity: e.config().queue_capacity,
            }));
        }
        Ok(())
    }
    /// An engine failure as a reply; a full queue says how long it will take
    /// to drain.
    pub(crate) fn engine_error(&self, e: EngineError) -> ApiError {
        let busy = matches!(e, EngineError::Busy { .. });
        let err = ApiError::from(e);
        if busy {
            err.with_retry_after(self.queue_wait_secs())
        } else {
            err
        }
    }
    /// Resolves once shutdown has begun.
    pub fn shutdown_signal(&self) -> watch::Receiver<bool> {
        self.inner.shutdown_tx.subscribe()
    }
    /// Registers an open WebSocket stream.
    pub fn stream_opened(&self) -> StreamGuard {
        self.inner.streams.fetch_add(1, Ordering::SeqCst);
        StreamGuard(self.clone())
    }
    /// Open WebSocket streams.
    pub fn open_streams(&self) -> usize {
        self.inner.streams.load(Ordering::SeqCst)
    }
    fn begin_shutdown(&self) {
        self.inner.shutdown_tx.send_replace(true);
    }
    pub fn uptime(&self) -> Duration {
        self.inner.started.elapsed()
    }
}

/// The router of every SPEC §4 route, with the request guards of
/// [`middleware`]: `/v1` routes check the origin, the key and the body size;
/// every route is timed, counted and bounded by the request timeout, and a
/// panicking handler answers 500 instead of dropping the connection.
pub fn app(state: AppState) -> Router {
    use axum::middleware::from_fn_with_state as guard;
    let v1 = Router::new()
        .route("/v1/sessions", post(routes::create_session))
        .route(
            "/v1/sessions/{id}",
            axum::routing::delete(routes::delete_session),
        )
        .route("/v1/sessions/{id}/frames", post(routes::post_frame))
        .route(
            "/v1/sessions/{id}/frames/latest.png",
            get(routes::latest_frame_png),
        )
        .route("/v1/sessions/{id}/stream", get(routes::stream))
        .route("/v1/sessions/{id}/vqa", post(routes::session_vqa))
        .route("/v1/track", post(routes::track_multipart))
        .route("/v1/vqa", post(routes::vqa_multipart))
        .route_layer(guard(state.clone(), middleware::refuse_oversized))
        .route_layer(guard(state.clone(), middleware::require_key))
        .route_layer(guard(state.clone(), middleware::check_origin));
    Router::new()
        .route("/healthz", get(routes::healthz))
        .route("/metrics", get(routes::metrics))
        .merge(v1)
        .route_layer(guard(state.clone(), middleware::request_timeout))
        .route_layer(guard(state.clone(), middleware::count_request))
        .fallback(routes::not_found)
        .method_not_allowed_fallback(routes::method_not_allowed)
        .layer(DefaultBodyLimit::max(state.config().max_body_bytes))
        .layer(tower_http::timeout::RequestBodyTimeoutLayer::new(
            state.config().body_timeout,
        ))
        .layer(tower_http::catch_panic::CatchPanicLayer::custom(
            middleware::panic_reply,
        ))
        .layer(axum::middleware::from_fn_with_state(
            state.clone(),
            middleware::name_replica,
        ))
        .with_state(state)
}

/// Serves `listener` until `shutdown` resolves, then stops accepting,
/// finishes every HTTP request and WebSocket frame in flight and every job
/// already queued, and returns — within `drain_timeout`: work still running
/// then is abandoned (logged). Expired sessions are swept meanwhile.
pub async fn run(
    listener: TcpListener,
    state: AppState,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    let sweeper = {
        let state = state.clone();
        let mut stop = state.shutdown_signal();
        let every = (state.config().session_ttl / 2)
            .clamp(Duration::from_millis(50), Duration::from_secs(30));
        tokio::spawn(async move {
            let mut tick = tokio::time::interval(every);
            loop {
                tokio::select! {
                    _ = tick.tick() => {
                        let n = state.sessions().sweep();
                        if n > 0 {
                            tracing::info!(expired = n, "sessions expired");
                        }
                    }
                    _ = stop.wait_for(|s| *s) => break,
                }
            }
        })
    };
    let fleet = tokio::spawn(sync::maintain(state.clone()));
    let connections = conn::accept(listener, state.clone(), shutdown).await;
    tracing::info!("shutting down: finishing work in flight");
    state.begin_shutdown();
    sweeper.abort();
    fleet.abort();
    let drain = {
        let state = state.clone();
        async move {
            connections.shutdown().await;
            // Upgraded WebSocket connections are not tracked by hyper; they saw
            // the shutdown signal and finish their frame in flight.
            while state.open_streams() > 0 {
                tokio::time::sleep(Duration::from_millis(10)).await;
            }
            let engine = state.engine().clone();
            if tokio::task::spawn_blocking(move || engine.shutdown())
                .await
                .is_err()
            {
                tracing::error!("engine shutdown panicked");
            }
        }
    };
    let limit = state.config().drain_timeout;
    let drained = tokio::time::timeout(limit, drain).await;
    sync::final_flush(&state).await;
    if drained.is_err() {
        tracing::warn!(
            secs = limit.as_secs_f64(),
            streams = state.open_streams(),
            jobs = state.engine().queue_depth() + state.engine().running(),
            "drain deadline passed; stopping with work unfinished"
        );
    }
    tracing::info!("server stopped");
    Ok(())
}
