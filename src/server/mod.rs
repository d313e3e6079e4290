//! The inference server (SPEC §4): HTTP + WebSocket over axum.
//!
//! # Layout
//! - [`ServerConfig`] / [`AppState`]: checked settings and what every handler
//!   shares (engine, sessions, metrics).
//! - [`app`]: the `Router` (kept apart from `main` so tests drive it on port 0).
//! - [`run`]: serves a listener until a shutdown future resolves, then
//!   finishes work in flight (HTTP requests, WebSocket frames, queued jobs).
//! - [`routes`]: the handlers; [`ws`]: the WebSocket stream, generic over
//!   `Sink`/`Stream`; [`error`]: [`ApiError`]; [`metrics`]: Prometheus;
//!   [`overlay`]: waypoints drawn into frames; [`cli`]: `trackvla serve`.
//!
//! The model runs on [`crate::engine`] threads; sessions live in
//! [`crate::session`]. See `docs/SERVER.md` for the wire format.

pub mod cli;
pub mod error;
pub mod metrics;
pub mod overlay;
pub mod routes;
pub mod ws;

use std::future::Future;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use axum::extract::{DefaultBodyLimit, MatchedPath, Request, State};
use axum::http::{header, StatusCode};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::Router;
use tokio::net::TcpListener;
use tokio::sync::watch;

use crate::engine::{Engine, EngineConfig};
use crate::model::preprocess::ImageLimits;
use crate::model::TrackVla;
use crate::session::SessionStore;
pub use error::ApiError;
use metrics::Metrics;

/// Checked server settings (flags and env resolved in [`cli`]).
#[derive(Debug, Clone)]
pub struct ServerConfig {
    /// With a key, every `/v1` route needs `Authorization: Bearer KEY`.
    pub api_key: Option<String>,
    /// Largest request body (a frame, a multipart upload, a JSON body); 413 above.
    pub max_body_bytes: usize,
    /// Accepted frame sizes, checked before decoding pixels; 400 outside.
    pub image_limits: ImageLimits,
    /// Idle time after which a session expires.
    pub session_ttl: Duration,
    /// Most live sessions; see [`crate::session`] for what happens at the cap.
    pub max_sessions: usize,
    /// Most frames in one stateless `/v1/track` or `/v1/vqa` request.
    pub max_request_frames: usize,
    pub engine: EngineConfig,
}

impl Default for ServerConfig {
    fn default() -> Self {
        Self {
            api_key: None,
            max_body_bytes: 8 * 1024 * 1024,
            image_limits: ImageLimits::default(),
            session_ttl: Duration::from_secs(300),
            max_sessions: 64,
            max_request_frames: 64,
            engine: EngineConfig::default(),
        }
    }
}

struct Shared {
    config: ServerConfig,
    engine: Engine,
    sessions: SessionStore,
    metrics: Metrics,
    /// Flips to `true` when shutdown begins; WebSocket streams watch it.
    shutdown_tx: watch::Sender<bool>,
    /// Open WebSocket streams; [`run`] waits for them to finish.
    streams: AtomicUsize,
    started: Instant,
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
        let sessions = SessionStore::new(config.session_ttl, config.max_sessions);
        let (shutdown_tx, _) = watch::channel(false);
        Ok(Self {
            inner: Arc::new(Shared {
                config,
                engine,
                sessions,
                metrics,
                shutdown_tx,
                streams: AtomicUsize::new(0),
                started: Instant::now(),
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

/// The router of every SPEC §4 route.
pub fn app(state: AppState) -> Router {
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
        .route_layer(middleware::from_fn_with_state(
            state.clone(),
            refuse_oversized,
        ))
        .route_layer(middleware::from_fn_with_state(state.clone(), require_key));
    Router::new()
        .route("/healthz", get(routes::healthz))
        .route("/metrics", get(routes::metrics))
        .merge(v1)
        .route_layer(middleware::from_fn_with_state(state.clone(), count_request))
        .fallback(routes::not_found)
        .method_not_allowed_fallback(routes::method_not_allowed)
        .layer(DefaultBodyLimit::max(state.config().max_body_bytes))
        .with_state(state)
}

/// Constant-time comparison, so the key cannot be guessed byte by byte.
fn same_key(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// `Authorization: Bearer KEY` on every `/v1` route when a key is set.
async fn require_key(
    State(state): State<AppState>,
    req: Request,
    next: Next,
) -> Result<Response, ApiError> {
    if let Some(key) = &state.config().api_key {
        let given = req
            .headers()
            .get(header::AUTHORIZATION)
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.strip_prefix("Bearer "))
            .map(str::trim);
        match given {
            Some(g) if same_key(g.as_bytes(), key.as_bytes()) => {}
            Some(_) => {
                return Err(ApiError::new(
                    StatusCode::UNAUTHORIZED,
                    "unauthorized",
                    "wrong API key",
                ))
            }
            None => {
                return Err(ApiError::new(
                    StatusCode::UNAUTHORIZED,
                    "unauthorized",
                    "missing API key; send `Authorization: Bearer KEY`",
                ))
            }
        }
    }
    Ok(next.run(req).await)
}

/// Refuses a body whose `Content-Length` is over the limit before reading
/// it (413), so a client learns at once and no bandwidth is wasted. Bodies
/// without a length are cut off at the limit by `DefaultBodyLimit` (also 413).
async fn refuse_oversized(
    State(state): State<AppState>,
    req: Request,
    next: Next,
) -> Result<Response, ApiError> {
    let max = state.config().max_body_bytes;
    let len = req
        .headers()
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse::<u64>().ok());
    if let Some(len) = len.filter(|&l| l > max as u64) {
        return Err(ApiError::new(
            StatusCode::PAYLOAD_TOO_LARGE,
            "body_too_large",
            format!("the body has {len} bytes, more than the limit of {max}; send smaller frames (JPEG) or raise --max-body-bytes"),
        ));
    }
    Ok(next.run(req).await)
}

/// Counts every routed request by route template and status, and times it.
async fn count_request(State(state): State<AppState>, req: Request, next: Next) -> Response {
    let route = req
        .extensions()
        .get::<MatchedPath>()
        .map(|p| p.as_str().to_owned())
        .unwrap_or_else(|| "unmatched".into());
    let t = Instant::now();
    let resp = next.run(req).await;
    let m = state.metrics();
    m.requests
        .with_label_values(&[route.as_str(), resp.status().as_str()])
        .inc();
    m.request_seconds
        .with_label_values(&[route.as_str()])
        .observe(t.elapsed().as_secs_f64());
    resp.into_response()
}

/// Serves `listener` until `shutdown` resolves, then stops accepting,
/// finishes every HTTP request and WebSocket frame in flight and every job
/// already queued, and returns. Expired sessions are swept meanwhile.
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
    let on_shutdown = {
        let state = state.clone();
        async move {
            shutdown.await;
            tracing::info!("shutting down: finishing work in flight");
            state.begin_shutdown();
        }
    };
    let served = axum::serve(listener, app(state.clone()))
        .with_graceful_shutdown(on_shutdown)
        .await;
    sweeper.abort();
    // Upgraded WebSocket connections are not tracked by axum; they saw the
    // shutdown signal and finish their frame in flight. Wait for them (bounded).
    let deadline = Instant::now() + Duration::from_secs(30);
    while state.open_streams() > 0 && Instant::now() < deadline {
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    let engine = state.engine().clone();
    if tokio::task::spawn_blocking(move || engine.shutdown())
        .await
        .is_err()
    {
        tracing::error!("engine shutdown panicked");
    }
    tracing::info!("server stopped");
    served
}
