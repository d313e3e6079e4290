//! trackvla — the TrackVLA vision-language-action model (paper: "TrackVLA:
//! Embodied Visual Tracking in the Wild") served to robots.
//!
//! # Layout
//! - [`config`]: checkpoint `config.json` → typed config; presets `tiny`, `trackvla-7b`.
//! - [`weights`]: safetensors / `.pth` / random weights, with named-tensor errors.
//! - [`model`]: every stage (`preprocess`, `vision`, `pooling`, `projector`,
//!   `prompt`, `tokenizer`, `llama`, `action_head`, `diffusion`) and
//!   [`model::TrackVla`], which chains them; [`model::loader`] resolves `--model`.
//! - [`device`]: `--device` / `--dtype` (`auto`: CUDA and bf16 when present), device sync for timing.
//! - [`dump`]: the SPEC §3 parity dump.
//! - [`error`]: the library's typed errors.
//! - [`control`]: waypoints → (v, ω) pure pursuit, shared by the simulator and robot clients.
//! - [`sim`]: the tracking simulator, EVT-Bench metrics, expert, baseline, closed-loop eval.
//! - [`engine`]: worker threads owning the model, bounded queue, oneshot replies.
//! - [`session`]: tracking sessions (history window, TTL, cap).
//! - [`server`]: the HTTP/WebSocket server of SPEC §4 (`trackvla serve`).
//! - [`client`]: the robot client (`trackvla client`): frames → stream → pure pursuit → (v, ω).
//! - [`bench`]: the load generator (`trackvla bench`): N emulated robots, FPS and latency.

pub mod bench;
pub mod client;
pub mod config;
pub mod control;
pub mod device;
pub mod dump;
pub mod engine;
pub mod error;
pub mod model;
pub mod progress;
pub mod protocol;
pub mod server;
pub mod session;
pub mod sim;
pub mod store;
pub mod train;
pub mod weights;

pub use error::{Error, Result};

/// Sets the CPU threads of the model's compute (`--threads`): candle's
/// kernels, the gemm crate and the packed bf16 kernel all run on rayon's
/// global pool, and candle sizes its work by `RAYON_NUM_THREADS`, so both
/// are set. Call once at start-up, before any other thread exists; `None`
/// keeps the defaults (one thread per core).
pub fn set_compute_threads(threads: Option<usize>) -> error::Result<()> {
    let Some(n) = threads else {
        return Ok(());
    };
    if n == 0 {
        return Err(error::Error::Invalid("--threads must be at least 1".into()));
    }
    std::env::set_var("RAYON_NUM_THREADS", n.to_string());
    rayon::ThreadPoolBuilder::new()
        .num_threads(n)
        .build_global()
        .map_err(|e| error::Error::Invalid(format!("--threads {n}: {e}")))
}

/// Keeps large tensor buffers on glibc's heap instead of fresh mmaps: every
/// candle op allocates its output, and with the default dynamic threshold
/// each multi-megabyte buffer is mmapped, page-faulted and unmapped again
/// (≈ 30 % of a training step goes to that churn without this). Call
/// once at start-up; a no-op on other platforms.
pub fn tune_allocator() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only sets allocator parameters; it is called before
    // any other thread exists.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 1 << 30);
        libc::mallopt(libc::M_TRIM_THRESHOLD, 1 << 30);
    }
}

/// [`tune_allocator`] for a long-running server: at most two malloc arenas
/// (each thread of tokio's blocking pool would otherwise get its own, and
/// every arena keeps its high-water mark of decoded frames), and freed memory
/// above 16 MiB at the top of a heap goes back to the OS, so a burst of large
/// frames does not stay resident for the life of the process.
pub fn tune_allocator_for_serving() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only sets allocator parameters; it is called before
    // the server starts its threads.
    unsafe {
        libc::mallopt(libc::M_ARENA_MAX, 2);
        libc::mallopt(libc::M_TRIM_THRESHOLD, 16 << 20);
    }
}

/// Milliseconds since `t`: the unit of every stage timing (replies, metrics, logs).
pub fn elapsed_ms(t: std::time::Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}
