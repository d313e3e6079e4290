//! `trackvla serve`: flags and env → [`ServerConfig`], model loading with a
//! spinner, a tokio runtime, and shutdown on SIGINT/SIGTERM.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use super::{run, AppState, Rate, ServerConfig};
use crate::engine::EngineConfig;
use crate::model::loader::{load_model, LoadOptions};
use crate::model::preprocess::ImageLimits;
use crate::model::TrackVla;
use anyhow::Context;

/// The shipped tiny checkpoint (`weights/tiny`), embedded so `trackvla serve`
/// works from any directory.
const TINY_CONFIG: &[u8] = include_bytes!("../../weights/tiny/config.json");
const TINY_WEIGHTS: &[u8] = include_bytes!("../../weights/tiny/model.safetensors");
const TINY_TOKENIZER: &[u8] = include_bytes!("../../weights/tiny/tokenizer.json");
/// Largest accepted duration flag, in seconds.
const MAX_SECS: u64 = 86_400;
/// Where the default model is looked for first (relative to the working dir).
const TINY_DIR: &str = "weights/tiny";

/// Flags of `trackvla serve`.
#[derive(clap::Args, Debug)]
pub struct ServeArgs {
    /// Checkpoint folder, or a preset name (`tiny`, `trackvla-7b`) for random
    /// weights. Default: the tiny checkpoint of `weights/tiny` (embedded).
    #[arg(long)]
    pub model: Option<String>,
    /// Compute dtype; auto: bf16 on CUDA and, for full-width models, on a CPU
    /// with AVX-512 BF16 (packed kernel); else f32.
    #[arg(long, value_enum, default_value = "auto")]
    pub dtype: crate::device::DtypeArg,
    /// Quantize the LLM's linear layers at load.
    #[arg(long, value_enum)]
    pub quantize: Option<crate::model::loader::Quantize>,
    /// auto (CUDA if present, else CPU), cpu, cuda or cuda:N (CUDA needs a
    /// build with `--features cuda`).
    #[arg(long, default_value = "auto")]
    pub device: String,
    /// Synchronise the device at stage boundaries so that `timing_ms` and the
    /// stage metrics are device times (costs some GPU throughput; no effect on
    /// the CPU).
    #[arg(long)]
    pub synced_timing: bool,
    /// Address to listen on (`HOST:PORT`; port 0 picks a free one).
    #[arg(long, env = "TRACKVLA_ADDR", default_value = "127.0.0.1:8080")]
    pub addr: String,
    /// Require `Authorization: Bearer KEY` on every /v1 route.
    #[arg(long, env = "TRACKVLA_API_KEY", hide_env_values = true)]
    pub api_key: Option<String>,
    /// Seconds an idle session lives.
    #[arg(long, default_value_t = 300)]
    pub session_ttl_secs: u64,
    /// Most live sessions; creating more is refused with 503 until one is
    /// deleted or expires.
    #[arg(long, default_value_t = 64)]
    pub max_sessions: usize,
    /// Model jobs that may wait; beyond that requests get 503 + Retry-After.
    #[arg(long, default_value_t = 32)]
    pub queue_capacity: usize,
    /// Model worker threads.
    #[arg(long, default_value_t = 1)]
    pub workers: usize,
    /// Most tracking frames (of different sessions) run through the model as
    /// one batch; 1 turns batching off.
    #[arg(long, default_value_t = 8)]
    pub max_batch: usize,
    /// Largest request body in bytes (413 above).
    #[arg(long, default_value_t = 8 * 1024 * 1024)]
    pub max_body_bytes: usize,
    /// Largest accepted image side in pixels.
    #[arg(long, default_value_t = 4096)]
    pub max_image_side: u32,
    /// Most pixels (width × height) in a frame, checked from its header.
    #[arg(long, default_value_t = 4_194_304)]
    pub max_image_pixels: u64,
    /// Largest ratio of a frame's long side to its short side.
    #[arg(long, default_value_t = 4.0)]
    pub max_image_aspect: f64,
    /// Requests decoding frames at once (default: the number of cores).
    #[arg(long)]
    pub max_decodes: Option<usize>,
    /// Browser origin allowed on /v1 routes (repeat, or comma-separated in
    /// the env); requests with any other `Origin` header get 403. `*` allows all.
    #[arg(long, env = "TRACKVLA_ALLOWED_ORIGINS", value_delimiter = ',')]
    pub allowed_origin: Vec<String>,
    /// Open TCP connections; one more is answered 503 and closed.
    #[arg(long, default_value_t = 256)]
    pub max_connections: usize,
    /// Seconds a client has to send a request's headers.
    #[arg(long, default_value_t = 10)]
    pub header_timeout_secs: u64,
    /// Longest pause, in seconds, between two pieces of a request body.
    #[arg(long, default_value_t = 10)]
    pub body_timeout_secs: u64,
    /// Longest a request may take, in seconds (body and model work included); 408 after.
    #[arg(long, default_value_t = 60)]
    pub request_timeout_secs: u64,
    /// Seconds work in flight may take to finish after SIGINT/SIGTERM (a
    /// second signal exits at once).
    #[arg(long, default_value_t = 30)]
    pub drain_timeout_secs: u64,
    /// Seconds between pings on a WebSocket stream.
    #[arg(long, default_value_t = 10)]
    pub ws_ping_secs: u64,
    /// Seconds without any client message (pongs included) before a
    /// WebSocket stream is closed.
    #[arg(long, default_value_t = 30)]
    pub ws_idle_secs: u64,
    /// Sessions one client address may create per minute (burst: --session-burst); 0 = no limit.
    #[arg(long, default_value_t = 60)]
    pub session_rate_per_min: u32,
    /// Sessions one client address may create at once.
    #[arg(long, default_value_t = 20)]
    pub session_burst: u32,
    /// Failed authentications one client address may make per minute (and at
    /// once) before it is answered 429; 0 = no limit.
    #[arg(long, default_value_t = 10)]
    pub auth_failures_per_min: u32,
    /// Frames of one session in flight at once (one running, the rest
    /// waiting); one more gets 503 `session_busy`.
    #[arg(long, default_value_t = 2)]
    pub session_queue: usize,
    /// Seconds a model job may take from submission; a job past it is
    /// answered 503 `deadline_exceeded` (not run, or stopped between stages).
    #[arg(long, default_value_t = 30)]
    pub job_timeout_secs: u64,
    /// Longest instruction or question in bytes (400 `text_too_long`).
    #[arg(long, default_value_t = 1024)]
    pub max_text_bytes: usize,
    /// Shared session store of a fleet, `redis://[:PASSWORD@]HOST:PORT[/DB]`:
    /// any replica can then answer any session, and sessions survive a
    /// replica. Default: sessions live in this process. Prefer the env
    /// variable for a URL with a password (command lines are visible to `ps`).
    #[arg(long, env = "TRACKVLA_SESSION_STORE", hide_env_values = true)]
    pub session_store: Option<String>,
    /// This replica's name in the `X-Trackvla-Replica` response header
    /// (default: the address it listens on, HOST:PORT).
    #[arg(long, env = "TRACKVLA_REPLICA_ID")]
    pub replica_id: Option<String>,
    /// A reverse proxy (its IP address; repeat, or comma-separated in the
    /// env) whose `X-Forwarded-For` names the client for the per-address
    /// rate limits. Requests from other peers are keyed on the peer.
    #[arg(long, env = "TRACKVLA_TRUSTED_PROXIES", value_delimiter = ',')]
    pub trusted_proxy: Vec<std::net::IpAddr>,
    /// Longest wait for one reply of the session store, in milliseconds.
    #[arg(long, default_value_t = 500)]
    pub store_timeout_ms: u64,
}

/// How long a frame's lease on a session lasts in the shared store without
/// renewal (renewed every third of it while the frame runs): a replica that
/// dies mid-frame holds its session up for at most this long.
const STORE_LEASE: Duration = Duration::from_secs(3);

impl ServeArgs {
    /// The checked server settings.
    pub fn config(&self) -> anyhow::Result<ServerConfig> {
        anyhow::ensure!(self.max_sessions > 0, "--max-sessions must be at least 1");
        anyhow::ensure!(self.workers > 0, "--workers must be at least 1");
        anyhow::ensure!(self.max_batch > 0, "--max-batch must be at least 1");
        anyhow::ensure!(
            self.queue_capacity > 0,
            "--queue-capacity must be at least 1"
        );
        anyhow::ensure!(
            self.session_ttl_secs > 0,
            "--session-ttl-secs must be at least 1"
        );
        for (flag, v) in [
            ("--max-connections", self.max_connections as u64),
            ("--header-timeout-secs", self.header_timeout_secs),
            ("--body-timeout-secs", self.body_timeout_secs),
            ("--request-timeout-secs", self.request_timeout_secs),
            ("--drain-timeout-secs", self.drain_timeout_secs),
            ("--ws-ping-secs", self.ws_ping_secs),
            ("--ws-idle-secs", self.ws_idle_secs),
            ("--session-queue", self.session_queue as u64),
            ("--job-timeout-secs", self.job_timeout_secs),
            ("--max-text-bytes", self.max_text_bytes as u64),
            ("--session-ttl-secs", self.session_ttl_secs),
        ] {
            anyhow::ensure!(v > 0, "{flag} must be at least 1");
            // Durations are added to clock readings; keep them far from overflow.
            anyhow::ensure!(
                !flag.ends_with("-secs") || v <= MAX_SECS,
                "{flag} must be at most {MAX_SECS} (a day)"
            );
        }
        anyhow::ensure!(
            self.max_decodes != Some(0),
            "--max-decodes must be at least 1"
        );
        let api_key = match &self.api_key {
            Some(k) if k.trim().is_empty() => anyhow::bail!(
                "the API key (--api-key / TRACKVLA_API_KEY) is set but empty; set a key, or unset it to serve without one"
            ),
            k => k.clone(),
        };
        let limits = ImageLimits::default();
        anyhow::ensure!(
            self.max_image_pixels >= u64::from(limits.min_side).pow(2),
            "--max-image-pixels must be at least {}",
            u64::from(limits.min_side).pow(2)
        );
        anyhow::ensure!(
            self.max_image_aspect >= 1.0,
            "--max-image-aspect must be at least 1"
        );
        let defaults = ServerConfig::default();
        anyhow::ensure!(
            self.max_image_side >= limits.min_side,
            "--max-image-side must be at least {}",
            limits.min_side
        );
        let secs = Duration::from_secs;
        // A renewal (every third of the lease) must be answered before the next.
        let most = (STORE_LEASE / 3).as_millis() as u64;
        anyhow::ensure!(
            (1..=most).contains(&self.store_timeout_ms),
            "--store-timeout-ms must be 1–{most}"
        );
        let store = match &self.session_store {
            Some(url) if url.trim().is_empty() => anyhow::bail!(
                "the session store (--session-store / TRACKVLA_SESSION_STORE) is set but empty"
            ),
            Some(url) => {
                // The URL may hold a password: name only its scheme in errors.
                anyhow::ensure!(
                    !url.starts_with("rediss://"),
                    "rediss:// (TLS to redis) is not built in: reach redis over a private network or a TLS tunnel and use redis://"
                );
                anyhow::ensure!(
                    url.starts_with("redis://"),
                    "the session store must be a redis://… URL"
                );
                Some(crate::store::StoreConfig {
                    url: url.clone(),
                    // Set once the model is loaded (its fingerprint).
                    namespace: String::new(),
                    ttl: secs(self.session_ttl_secs),
                    max_sessions: self.max_sessions,
                    window: 0,
                    lease: STORE_LEASE,
                    timeout: Duration::from_millis(self.store_timeout_ms),
                })
            }
            None => None,
        };
        if let Some(id) = &self.replica_id {
            anyhow::ensure!(
                !id.is_empty() && id.len() <= 128 && id.bytes().all(|b| b.is_ascii_graphic()),
                "--replica-id must be 1–128 visible ASCII characters"
            );
        }
        Ok(ServerConfig {
            trusted_proxies: self.trusted_proxy.clone(),
            store,
            replica_id: self.replica_id.clone().unwrap_or_default(),
            api_key,
            allowed_origins: self.allowed_origin.clone(),
            max_decodes: self.max_decodes.unwrap_or(defaults.max_decodes),
            max_connections: self.max_connections,
            header_timeout: secs(self.header_timeout_secs),
            body_timeout: secs(self.body_timeout_secs),
            request_timeout: secs(self.request_timeout_secs),
            drain_timeout: secs(self.drain_timeout_secs),
            ws_ping_interval: secs(self.ws_ping_secs),
            ws_idle_timeout: secs(self.ws_idle_secs),
            session_rate: Rate {
                per_minute: self.session_rate_per_min,
                burst: self.session_burst.max(1),
            },
            auth_failure_rate: Rate {
                per_minute: self.auth_failures_per_min,
                burst: self.auth_failures_per_min.max(1),
            },
            max_queued_frames: self.session_queue,
            max_body_bytes: self.max_body_bytes,
            image_limits: ImageLimits {
                max_side: self.max_image_side,
                max_pixels: self.max_image_pixels,
                max_aspect: self.max_image_aspect,
                ..limits
            },
            session_ttl: Duration::from_secs(self.session_ttl_secs),
            max_sessions: self.max_sessions,
            engine: EngineConfig {
                workers: self.workers,
                queue_capacity: self.queue_capacity,
                max_batch: self.max_batch,
                job_timeout: secs(self.job_timeout_secs),
                max_text_bytes: self.max_text_bytes,
                ..EngineConfig::default()
            },
            ..ServerConfig::default()
        })
    }
}

/// The default model folder: `weights/tiny` if present, else the embedded
/// copy written once to a temporary folder.
fn default_model_dir() -> anyhow::Result<PathBuf> {
    if Path::new(TINY_DIR).join("config.json").is_file() {
        return Ok(PathBuf::from(TINY_DIR));
    }
    let dir = std::env::temp_dir().join(format!(
        "trackvla-tiny-{}-{}",
        env!("CARGO_PKG_VERSION"),
        TINY_WEIGHTS.len()
    ));
    let files: [(&str, &[u8]); 3] = [
        ("config.json", TINY_CONFIG),
        ("model.safetensors", TINY_WEIGHTS),
        ("tokenizer.json", TINY_TOKENIZER),
    ];
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    for (name, bytes) in files {
        let p = dir.join(name);
        let same = std::fs::metadata(&p)
            .map(|m| m.len() == bytes.len() as u64)
            .unwrap_or(false);
        if !same {
            std::fs::write(&p, bytes).with_context(|| format!("writing {}", p.display()))?;
        }
    }
    Ok(dir)
}

/// Loads the model with a spinner on the terminal (hidden when not a tty).
fn load(args: &ServeArgs) -> anyhow::Result<(TrackVla, String)> {
    let name = match &args.model {
        Some(m) => m.clone(),
        None => default_model_dir()?.display().to_string(),
    };
    let device = crate::device::parse_device(&args.device)?;
    let opts = LoadOptions {
        dtype: args
            .dtype
            .resolve(&device, crate::model::loader::llm_width(&name)),
        quantize: args.quantize,
        device,
        ..Default::default()
    };
    let spinner = indicatif::ProgressBar::new_spinner();
    spinner.set_message(format!("loading model {name}"));
    spinner.enable_steady_tick(Duration::from_millis(100));
    let t = Instant::now();
    let m = load_model(&name, &opts).with_context(|| format!("loading model {name}"));
    spinner.finish_and_clear();
    let mut m = m?;
    m.set_synced_timing(args.synced_timing);
    tracing::info!(
        model = %name,
        secs = t.elapsed().as_secs_f64(),
        vision_layers = m.config.vision.num_layers,
        llm_layers = m.config.llm.num_hidden_layers,
        llm_width = m.config.llm.hidden_size,
        can_track = m.can_track(),
        history_frames = m.config.history_frames,
        device = %crate::engine::device_name(m.device()),
        dtype = m.dtype_name(),
        cpu_kernel = m.cpu_kernel().map(|k| k.name()),
        "model loaded"
    );
    Ok((m, name))
}

/// Resolves on SIGINT (Ctrl-C) or SIGTERM.
pub async fn shutdown_signal() {
    let ctrl_c = async {
        if tokio::signal::ctrl_c().await.is_err() {
            std::future::pending::<()>().await;
        }
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => tracing::info!("SIGINT received"),
        _ = term => tracing::info!("SIGTERM received"),
    }
}

/// `trackvla serve`: load, bind, serve until a signal, finish in-flight work.
pub fn serve_main(args: ServeArgs) -> anyhow::Result<()> {
    let mut config = args.config()?;
    let (model, name) = load(&args)?;
    if let Some(store) = &mut config.store {
        let quantize = args.quantize.map(|q| format!("{q:?}"));
        // Packed bf16 and candle's bf16 differ in their numbers (and in the
        // dtype of the history they store): their replicas must not share.
        let kind = match (model.device().is_cpu(), model.cpu_kernel()) {
            (true, Some(k)) => format!("cpu+{}", k.name()),
            (true, None) => "cpu".to_string(),
            (false, _) => "cuda".to_string(),
        };
        store.namespace =
            crate::model::fingerprint(&name, model.dtype(), quantize.as_deref(), 0, &kind)
                .context("fingerprinting the model for the session store")?;
        store.window = model.config.history_frames;
        tracing::info!(
            fingerprint = %store.namespace,
            "sessions are kept in the shared session store"
        );
    }
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .thread_name("trackvla-http")
        .build()
        .context("starting the tokio runtime")?;
    let served = rt.block_on(async move {
        let listener = tokio::net::TcpListener::bind(&args.addr)
            .await
            .with_context(|| format!("binding {}; is the port in use?", args.addr))?;
        let local = listener.local_addr()?;
        if config.api_key.is_none() {
            tracing::warn!("no API key: every /v1 route is open to anyone who can reach {local}; set TRACKVLA_API_KEY to require one");
        }
        let auth = if config.api_key.is_some() {
            "API key required"
        } else {
            "no API key"
        };
        if config.replica_id.is_empty() {
            config.replica_id = local.to_string();
        }
        let state = AppState::new(Arc::new(model), config)?;
        tracing::info!(addr = %local, auth, "listening on http://{local}");
        // The first signal drains; a second one exits at once.
        let (first_tx, first_rx) = tokio::sync::oneshot::channel::<()>();
        tokio::spawn(async move {
            shutdown_signal().await;
            let _ = first_tx.send(());
            shutdown_signal().await;
            tracing::warn!("second signal: exiting without finishing work in flight");
            std::process::exit(130);
        });
        run(listener, state, async move {
            let _ = first_rx.await;
        })
        .await?;
        anyhow::Ok(())
    });
    // Past the drain deadline, blocking tasks (an engine still finishing a
    // job) must not hold the process: do not wait for them.
    rt.shutdown_background();
    served
}
