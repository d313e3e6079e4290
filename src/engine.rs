//! The engine: OS worker threads that own the model, fed by a bounded queue.
//!
//! The model never runs on tokio worker threads (STYLE convention 4). Each
//! request is a [`Job`] carrying its own oneshot reply channel; jobs wait in a
//! bounded `std::sync::mpsc::sync_channel`. When the queue is full,
//! [`Engine::track`] / [`Engine::vqa`] fail at once with [`EngineError::Busy`]
//! (the server answers 503 + `Retry-After`) instead of growing memory.
//!
//! A job carries the frames already encoded (`history`, e.g. a session's
//! window) plus new decoded images; the worker encodes only the new images,
//! so every frame passes through the vision tower once, and returns their
//! tokens for the caller to keep.
//!
//! **Batching**: a worker that takes a tracking job also takes the tracking
//! jobs already waiting behind it (up to [`EngineConfig::max_batch`]) and
//! runs them as one batch: one vision-tower call over all their new frames
//! and one [`TrackVla::track_batch`] through the LLM and action head. On a
//! CPU the weights are then read once per batch instead of once per frame,
//! which is what bounds a small-batch LLM step. Each job still gets its own
//! reply, equal to the unbatched one (padding is masked, RoPE is relative);
//! if the batch fails, its jobs are rerun one by one so an error reaches only
//! the job that caused it. Frames of one session never share a batch: a
//! session submits its next frame only after the previous reply
//! ([`crate::session`]), so per-session order is kept.
//!
//! [`Engine::shutdown`] stops taking jobs, lets the workers finish every job
//! already queued, and joins them.

use std::panic::AssertUnwindSafe;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, SyncSender, TrySendError};
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use image::RgbImage;
use tokio::sync::oneshot;

use crate::model::{FrameTokens, Noise, TrackOutput, TrackRequest, TrackVla};

/// How many threads run the model and how many jobs may wait for them.
#[derive(Debug, Clone, Copy)]
pub struct EngineConfig {
    /// Worker threads, each running whole jobs. On CPU, candle already spreads
    /// one matmul over all cores, so 1 is the sensible default.
    pub workers: usize,
    /// Jobs that may wait (not counting the ones being run) before
    /// submissions are refused with [`EngineError::Busy`].
    pub queue_capacity: usize,
    /// Most tracking jobs run as one batch (1 = no batching).
    pub max_batch: usize,
    /// After the last batch had k > 1 jobs, how long a worker waits for k
    /// jobs before running a smaller batch (never waits when alone).
    pub batch_window: Duration,
}

impl Default for EngineConfig {
    fn default() -> Self {
        Self {
            workers: 1,
            queue_capacity: 32,
            max_batch: 8,
            batch_window: Duration::from_millis(5),
        }
    }
}

/// Why a job did not produce a result.
#[derive(Debug, thiserror::Error)]
pub enum EngineError {
    #[error("the model queue is full ({capacity} waiting); retry shortly")]
    Busy { capacity: usize },
    #[error("the server is shutting down")]
    Closed,
    #[error(transparent)]
    Model(#[from] crate::Error),
    #[error("the model worker failed: {0}")]
    Panicked(String),
}

/// One tracking step: `history` (already encoded, oldest first) + `images`
/// (new frames, oldest first; the last one is the current frame).
pub struct TrackJob {
    pub history: Vec<FrameTokens>,
    pub images: Vec<RgbImage>,
    pub instruction: String,
    pub noise: Noise,
}

/// The result of a [`TrackJob`].
pub struct TrackResult {
    /// Tokens of `images`, oldest first.
    pub new_frames: Vec<FrameTokens>,
    pub output: TrackOutput,
    /// Preprocess + vision tower + pooling of the new images (of the whole
    /// batch when the job ran in one).
    pub vision_ms: f64,
    /// How many jobs ran in the batch this job was part of (1 = alone).
    pub batch_size: usize,
}

impl TrackResult {
    /// Model time spent on this job: its batch's stage times over the batch size.
    pub fn model_ms(&self) -> f64 {
        (self.vision_ms + self.output.times.llm_ms + self.output.times.action_ms)
            / self.batch_size.max(1) as f64
    }
}

/// A question over `history` followed by the new `images`.
pub struct VqaJob {
    pub history: Vec<FrameTokens>,
    pub images: Vec<RgbImage>,
    pub question: String,
}

/// The result of a [`VqaJob`].
pub struct VqaResult {
    pub answer: String,
    pub vision_ms: f64,
    pub llm_ms: f64,
}

type Reply<T> = oneshot::Sender<Result<T, EngineError>>;

enum Job {
    Track(TrackJob, Reply<TrackResult>),
    Vqa(VqaJob, Reply<VqaResult>),
    /// Sent once per worker at shutdown, after every real job.
    Stop,
}

/// A gate the workers pass after taking a job and before running it; closed,
/// it holds them. Used by tests to fill the queue deterministically.
struct Gate {
    open: Mutex<bool>,
    cv: Condvar,
}

impl Gate {
    fn wait_open(&self) {
        let mut open = self.open.lock().unwrap_or_else(|e| e.into_inner());
        while !*open {
            open = self.cv.wait(open).unwrap_or_else(|e| e.into_inner());
        }
    }
    fn set(&self, value: bool) {
        *self.open.lock().unwrap_or_else(|e| e.into_inner()) = value;
        self.cv.notify_all();
    }
}

struct Inner {
    model: Arc<TrackVla>,
    config: EngineConfig,
    tx: SyncSender<Job>,
    /// Jobs accepted but not yet taken by a worker.
    queued: AtomicUsize,
    /// Jobs taken by a worker and not yet answered.
    running: AtomicUsize,
    closed: AtomicBool,
    /// Most jobs run in one batch so far.
    largest_batch: AtomicUsize,
    gate: Gate,
    workers: Mutex<Vec<JoinHandle<()>>>,
}

/// Handle to the worker threads; cheap to clone.
#[derive(Clone)]
pub struct Engine {
    inner: Arc<Inner>,
}

impl Engine {
    /// Starts `config.workers` threads sharing `model`.
    pub fn start(model: Arc<TrackVla>, config: EngineConfig) -> std::io::Result<Self> {
        let workers = config.workers.max(1);
        let (tx, rx) = sync_channel::<Job>(config.queue_capacity);
        let inner = Arc::new(Inner {
            model,
            config: EngineConfig {
                workers,
                queue_capacity: config.queue_capacity,
                max_batch: config.max_batch.max(1),
                batch_window: config.batch_window,
            },
            tx,
            queued: AtomicUsize::new(0),
            running: AtomicUsize::new(0),
            closed: AtomicBool::new(false),
            largest_batch: AtomicUsize::new(0),
            gate: Gate {
                open: Mutex::new(true),
                cv: Condvar::new(),
            },
            workers: Mutex::new(Vec::new()),
        });
        let rx = Arc::new(Mutex::new(rx));
        let mut handles = Vec::with_capacity(workers);
        for i in 0..workers {
            let rx = rx.clone();
            let inner2 = inner.clone();
            let h = std::thread::Builder::new()
                .name(format!("trackvla-engine-{i}"))
                .spawn(move || worker(&inner2, &rx))?;
            handles.push(h);
        }
        *inner.workers.lock().unwrap_or_else(|e| e.into_inner()) = handles;
        Ok(Self { inner })
    }

    pub fn model(&self) -> &Arc<TrackVla> {
        &self.inner.model
    }

    pub fn config(&self) -> EngineConfig {
        self.inner.config
    }

    /// Jobs accepted and waiting for a worker.
    pub fn queue_depth(&self) -> usize {
        self.inner.queued.load(Ordering::SeqCst)
    }

    /// Jobs a worker is running now.
    pub fn running(&self) -> usize {
        self.inner.running.load(Ordering::SeqCst)
    }

    /// The most tracking jobs run as one batch so far (0 before any).
    pub fn largest_batch(&self) -> usize {
        self.inner.largest_batch.load(Ordering::SeqCst)
    }

    /// Holds (`false`) or releases (`true`) the workers after they take their
    /// next job. For tests and maintenance; jobs still queue up to capacity.
    pub fn set_running(&self, run: bool) {
        self.inner.gate.set(run);
    }

    fn submit(&self, job: Job) -> Result<(), EngineError> {
        if self.inner.closed.load(Ordering::SeqCst) {
            return Err(EngineError::Closed);
        }
        self.inner.queued.fetch_add(1, Ordering::SeqCst);
        match self.inner.tx.try_send(job) {
            Ok(()) => Ok(()),
            Err(e) => {
                self.inner.queued.fetch_sub(1, Ordering::SeqCst);
                match e {
                    TrySendError::Full(_) => Err(EngineError::Busy {
                        capacity: self.inner.config.queue_capacity,
                    }),
                    TrySendError::Disconnected(_) => Err(EngineError::Closed),
                }
            }
        }
    }

    /// Queues a tracking step and waits for its result.
    pub async fn track(&self, job: TrackJob) -> Result<TrackResult, EngineError> {
        let (tx, rx) = oneshot::channel();
        self.submit(Job::Track(job, tx))?;
        rx.await.map_err(|_| EngineError::Closed)?
    }

    /// Queues a question and waits for its answer.
    pub async fn vqa(&self, job: VqaJob) -> Result<VqaResult, EngineError> {
        let (tx, rx) = oneshot::channel();
        self.submit(Job::Vqa(job, tx))?;
        rx.await.map_err(|_| EngineError::Closed)?
    }

    /// Refuses new jobs, lets the workers finish every queued job, joins them.
    /// Blocking: call from a plain thread or `spawn_blocking`.
    pub fn shutdown(&self) {
        if self.inner.closed.swap(true, Ordering::SeqCst) {
            return;
        }
        self.inner.gate.set(true);
        let handles =
            std::mem::take(&mut *self.inner.workers.lock().unwrap_or_else(|e| e.into_inner()));
        for _ in 0..handles.len() {
            // Blocking send: FIFO, so Stop comes after every accepted job.
            if self.inner.tx.send(Job::Stop).is_err() {
                break;
            }
        }
        for h in handles {
            if h.join().is_err() {
                tracing::error!("an engine worker panicked while stopping");
            }
        }
    }
}

fn worker(inner: &Inner, rx: &Mutex<Receiver<Job>>) {
    // Size of this worker's last batch: under steady load from k sessions,
    // the next batch waits (at most `batch_window`) for k jobs, so batches
    // stay full instead of splitting into a 1-job batch for the first
    // session to resubmit and a (k−1)-job batch for the rest.
    let mut last_batch = 1usize;
    loop {
        let job = {
            let rx = rx.lock().unwrap_or_else(|e| e.into_inner());
            rx.recv()
        };
        let Ok(job) = job else { return };
        if matches!(job, Job::Stop) {
            return;
        }
        inner.queued.fetch_sub(1, Ordering::SeqCst);
        inner.running.fetch_add(1, Ordering::SeqCst);
        inner.gate.wait_open();
        let model = &inner.model;
        match job {
            Job::Track(job, reply) => {
                // Take the tracking jobs already waiting (FIFO, stopping at the
                // first other job, which runs right after the batch).
                let mut batch = vec![(job, reply)];
                let mut next = None;
                if inner.config.max_batch > 1 {
                    let target = last_batch.min(inner.config.max_batch);
                    let deadline = Instant::now() + inner.config.batch_window;
                    let rx = rx.lock().unwrap_or_else(|e| e.into_inner());
                    while batch.len() < inner.config.max_batch {
                        let now = Instant::now();
                        let got = if batch.len() < target && now < deadline {
                            rx.recv_timeout(deadline - now).ok()
                        } else {
                            rx.try_recv().ok()
                        };
                        match got {
                            Some(Job::Track(j, r)) => {
                                inner.queued.fetch_sub(1, Ordering::SeqCst);
                                inner.running.fetch_add(1, Ordering::SeqCst);
                                batch.push((j, r));
                            }
                            Some(other) => {
                                if !matches!(other, Job::Stop) {
                                    inner.queued.fetch_sub(1, Ordering::SeqCst);
                                    inner.running.fetch_add(1, Ordering::SeqCst);
                                }
                                next = Some(other);
                                break;
                            }
                            None => break,
                        }
                    }
                }
                let n = batch.len();
                last_batch = n;
                inner.largest_batch.fetch_max(n, Ordering::SeqCst);
                run_track_jobs(model, batch);
                inner.running.fetch_sub(n, Ordering::SeqCst);
                match next {
                    Some(Job::Vqa(job, reply)) => {
                        let _ = reply.send(guarded(|| run_vqa(model, job)));
                        inner.running.fetch_sub(1, Ordering::SeqCst);
                    }
                    Some(Job::Track(..)) => {} // never: the loop above takes them
                    Some(Job::Stop) => return,
                    None => {}
                }
            }
            Job::Vqa(job, reply) => {
                let _ = reply.send(guarded(|| run_vqa(model, job)));
                inner.running.fetch_sub(1, Ordering::SeqCst);
            }
            Job::Stop => {}
        }
    }
}

/// Runs tracking jobs as one batch (or alone when there is one), answering
/// each; when the batch fails, reruns them one by one so each job gets its
/// own result or error.
fn run_track_jobs(model: &TrackVla, jobs: Vec<(TrackJob, Reply<TrackResult>)>) {
    if jobs.len() == 1 {
        for (job, reply) in jobs {
            let _ = reply.send(guarded(|| run_track(model, job)));
        }
        return;
    }
    let (jobs, replies): (Vec<TrackJob>, Vec<Reply<TrackResult>>) = jobs.into_iter().unzip();
    match guarded(|| run_track_batch(model, &jobs)) {
        Ok(results) if results.len() == replies.len() => {
            for (res, reply) in results.into_iter().zip(replies) {
                let _ = reply.send(Ok(res));
            }
        }
        other => {
            if let Err(e) = other {
                tracing::debug!(error = %e, jobs = jobs.len(), "batch failed; running its jobs one by one");
            }
            for (job, reply) in jobs.into_iter().zip(replies) {
                let _ = reply.send(guarded(|| run_track(model, job)));
            }
        }
    }
}

/// Runs `f`, turning a panic into [`EngineError::Panicked`] so one bad job
/// cannot take a worker (and the server) down.
fn guarded<T>(f: impl FnOnce() -> crate::Result<T>) -> Result<T, EngineError> {
    match std::panic::catch_unwind(AssertUnwindSafe(f)) {
        Ok(r) => r.map_err(EngineError::Model),
        Err(p) => {
            let msg = p
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
                .unwrap_or_else(|| "panic".into());
            tracing::error!(panic = %msg, "model job panicked");
            Err(EngineError::Panicked(msg))
        }
    }
}

use crate::elapsed_ms as ms;

/// Encodes `images` (if any) → their tokens and the time it took.
fn encode(model: &TrackVla, images: &[RgbImage]) -> crate::Result<(Vec<FrameTokens>, f64)> {
    if images.is_empty() {
        return Ok((Vec::new(), 0.0));
    }
    let t = Instant::now();
    let frames = model.encode_images(images)?.frames()?;
    Ok((frames, ms(t)))
}

fn run_track(model: &TrackVla, job: TrackJob) -> crate::Result<TrackResult> {
    let _span = tracing::debug_span!("engine.track", frames = job.images.len()).entered();
    let (new_frames, vision_ms) = encode(model, &job.images)?;
    let mut all: Vec<&FrameTokens> = job.history.iter().chain(new_frames.iter()).collect();
    let current = all
        .pop()
        .ok_or_else(|| crate::Error::Invalid("at least one frame is needed".into()))?;
    let history: Vec<FrameTokens> = all.into_iter().cloned().collect();
    let output = model.track(&history, current, &job.instruction, &job.noise)?;
    Ok(TrackResult {
        new_frames,
        output,
        vision_ms,
        batch_size: 1,
    })
}

/// Several jobs: every new image through the vision tower in one call, then
/// one [`TrackVla::track_batch`].
fn run_track_batch(model: &TrackVla, jobs: &[TrackJob]) -> crate::Result<Vec<TrackResult>> {
    let _span = tracing::debug_span!("engine.track_batch", jobs = jobs.len()).entered();
    let images: Vec<RgbImage> = jobs.iter().flat_map(|j| j.images.iter().cloned()).collect();
    let (tokens, vision_ms) = encode(model, &images)?;
    let mut tokens = tokens.into_iter();
    let mut new_frames = Vec::with_capacity(jobs.len());
    let mut contexts = Vec::with_capacity(jobs.len());
    for job in jobs {
        let mine: Vec<FrameTokens> = tokens.by_ref().take(job.images.len()).collect();
        let mut all: Vec<FrameTokens> = job
            .history
            .iter()
            .cloned()
            .chain(mine.iter().cloned())
            .collect();
        let current = all
            .pop()
            .ok_or_else(|| crate::Error::Invalid("at least one frame is needed".into()))?;
        new_frames.push(mine);
        contexts.push((all, current));
    }
    let reqs: Vec<TrackRequest> = jobs
        .iter()
        .zip(&contexts)
        .map(|(job, (history, current))| TrackRequest {
            history,
            current,
            instruction: &job.instruction,
            noise: job.noise.clone(),
        })
        .collect();
    let outputs = model.track_batch(&reqs)?;
    let n = jobs.len();
    Ok(outputs
        .into_iter()
        .zip(new_frames)
        .map(|(output, new_frames)| TrackResult {
            new_frames,
            output,
            vision_ms,
            batch_size: n,
        })
        .collect())
}

fn run_vqa(model: &TrackVla, job: VqaJob) -> crate::Result<VqaResult> {
    let _span = tracing::debug_span!("engine.vqa", frames = job.images.len()).entered();
    let (new_frames, vision_ms) = encode(model, &job.images)?;
    let mut frames = job.history;
    frames.extend(new_frames);
    let out = model.vqa(&frames, &job.question)?;
    Ok(VqaResult {
        answer: out.answer,
        vision_ms,
        llm_ms: out.times.llm_ms,
    })
}
