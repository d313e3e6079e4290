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
//! **Deadlines and abandoned work**: every job carries a deadline
//! ([`EngineConfig::job_timeout`] after submission unless given). A worker
//! never runs a job whose caller has gone (its reply receiver was dropped,
//! e.g. the HTTP client disconnected) or whose deadline has passed; the
//! latter is answered [`EngineError::DeadlineExceeded`]. Both are counted
//! ([`Engine::skipped`]). A running job is checked again between stages
//! (after the vision tower, after the LLM), so a late job overruns its
//! deadline by at most one stage: the LLM forward of a tracking batch, or
//! the whole answer generation of a VQA job.
//!
//! **Text checks**: [`Engine::check_text`] refuses an instruction or question
//! over [`EngineConfig::max_text_bytes`] before tokenizing it, then empty
//! texts, texts holding any special or added token of the tokenizer, and
//! prompts over the context.
//!
//! **Health**: a panic inside a job is answered [`EngineError::Panicked`] and
//! the worker goes on; a worker thread that ends anyway before
//! [`Engine::shutdown`] makes [`Engine::healthy`] false.
//!
//! [`Engine::shutdown`] stops taking jobs, lets the workers finish every job
//! already queued, and joins them.

use std::panic::AssertUnwindSafe;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, SyncSender, TrySendError};
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use image::RgbImage;
use tokio::sync::oneshot;

use crate::model::{
    FrameTokens, HistoryFrame, HistoryTokens, Noise, TrackOutput, TrackRequest, TrackVla,
};

/// How many threads run the model, how many jobs may wait for them, and the
/// limits every job is held to.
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
    /// Deadline of a job submitted with [`Engine::track`] / [`Engine::vqa`],
    /// counted from submission (default 30 s). Past it the job is not started
    /// (or not continued) and is answered [`EngineError::DeadlineExceeded`].
    pub job_timeout: Duration,
    /// Longest instruction or question in bytes (default 1024), checked by
    /// [`Engine::check_text`] before any tokenizing so a huge text costs
    /// nothing, and again when a job is submitted.
    pub max_text_bytes: usize,
}

impl Default for EngineConfig {
    fn default() -> Self {
        Self {
            workers: 1,
            queue_capacity: 32,
            max_batch: 8,
            batch_window: Duration::from_millis(5),
            job_timeout: Duration::from_secs(30),
            max_text_bytes: 1024,
        }
    }
}

/// What routes need to know about the loaded model and the engine's limits,
/// computed once at start (so no handler reaches into the model).
#[derive(Debug, Clone)]
pub struct ModelInfo {
    /// The checkpoint has an action head (else it answers VQA only).
    pub can_track: bool,
    /// Frames of history a tracking step sees before the current frame.
    pub history_frames: usize,
    /// Seconds between waypoints (0 without an action head).
    pub waypoint_dt: f32,
    /// Camera height in metres used to draw waypoints into frames (0.4, the
    /// config default, without an action head).
    pub camera_height: f32,
    /// Longest instruction or question in bytes ([`EngineConfig::max_text_bytes`]).
    pub max_text_bytes: usize,
    /// The LLM context in tokens (prompt plus, for VQA, the answer).
    pub context_tokens: usize,
    /// Longest VQA answer in tokens.
    pub max_new_tokens: usize,
    /// Side of the vision tower's square input crop in pixels.
    pub image_size: usize,
    /// Where the model runs: `cpu`, `cuda:N` or `metal:N`.
    pub device: String,
    /// The compute dtype (`f32`, `f16`, `bf16`).
    pub dtype: String,
    /// The CPU kernel of packed bf16 linear layers (`avx512-bf16`), if any.
    pub cpu_kernel: Option<String>,
}

/// `cpu`, `cuda:N` or `metal:N`: a device as flags and `/healthz` name it.
pub fn device_name(device: &candle_core::Device) -> String {
    match device.location() {
        candle_core::DeviceLocation::Cpu => "cpu".into(),
        candle_core::DeviceLocation::Cuda { gpu_id } => format!("cuda:{gpu_id}"),
        candle_core::DeviceLocation::Metal { gpu_id } => format!("metal:{gpu_id}"),
    }
}

impl ModelInfo {
    fn new(model: &TrackVla, config: &EngineConfig) -> Self {
        let head = model.config.action_head.as_ref();
        Self {
            can_track: model.can_track(),
            history_frames: model.config.history_frames,
            waypoint_dt: head.map(|a| a.waypoint_dt).unwrap_or(0.0),
            camera_height: head.map(|a| a.camera_height).unwrap_or(0.4),
            image_size: model.config.vision.image_size,
            max_text_bytes: config.max_text_bytes,
            context_tokens: model.config.llm.max_position_embeddings,
            max_new_tokens: model.config.max_new_tokens,
            device: device_name(model.device()),
            dtype: model.dtype_name().to_string(),
            cpu_kernel: model.cpu_kernel().map(|k| k.name().to_string()),
        }
    }
}

/// Which prompt a user text goes into.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TextKind {
    /// A tracking instruction (checked against a full history window).
    Instruction,
    /// A VQA question (checked against one frame plus the answer).
    Question,
}

impl TextKind {
    /// `instruction` or `question`, as error messages name it.
    pub fn name(self) -> &'static str {
        match self {
            Self::Instruction => "instruction",
            Self::Question => "question",
        }
    }
}

/// Jobs not run, by reason, since the engine started.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SkippedJobs {
    /// Dropped unrun (or stopped between stages) because their caller was
    /// gone: nobody would read the answer.
    pub abandoned: u64,
    /// Answered [`EngineError::DeadlineExceeded`], before starting or
    /// between stages.
    pub deadline: u64,
}

/// Why a job did not produce a result.
#[derive(Debug, thiserror::Error)]
pub enum EngineError {
    #[error("the model queue is full ({capacity} waiting); retry shortly")]
    Busy { capacity: usize },
    #[error("the server is shutting down")]
    Closed,
    #[error("the job missed its deadline ({stage}); the server is overloaded, retry shortly")]
    DeadlineExceeded {
        /// Where it stopped: `before it started`, `after the vision tower`, `after the LLM`.
        stage: &'static str,
    },
    #[error(transparent)]
    Model(#[from] crate::Error),
    #[error("the model worker failed: {0}")]
    Panicked(String),
}

/// One tracking step: `history` (already encoded, oldest first) + `images`
/// (new frames, oldest first; the last one is the current frame).
pub struct TrackJob {
    pub history: Vec<HistoryFrame>,
    pub images: Vec<RgbImage>,
    pub instruction: String,
    pub noise: Noise,
}

/// The result of a [`TrackJob`].
pub struct TrackResult {
    /// `images` as history frames (coarse tokens in storage of their own),
    /// oldest first, for the caller to keep.
    pub new_frames: Vec<HistoryFrame>,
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
    pub history: Vec<HistoryFrame>,
    pub images: Vec<RgbImage>,
    pub question: String,
}

/// The result of a [`VqaJob`].
pub struct VqaResult {
    pub answer: String,
    pub vision_ms: f64,
    pub llm_ms: f64,
}

/// Where a job's answer goes and by when it is wanted.
struct Ticket<T> {
    reply: oneshot::Sender<Result<T, EngineError>>,
    deadline: Instant,
}

impl<T> Ticket<T> {
    /// Between stages: `Ok(false)` when the caller is gone (stop, nobody
    /// reads the answer), [`crate::Error::DeadlineExceeded`] when late.
    fn still_wanted(&self, stage: &'static str) -> crate::Result<bool> {
        if self.reply.is_closed() {
            return Ok(false);
        }
        if Instant::now() >= self.deadline {
            return Err(crate::Error::DeadlineExceeded { stage });
        }
        Ok(true)
    }
}

/// Test-only faults, to check that the engine survives them.
#[cfg(test)]
#[derive(Debug, Clone, Copy)]
enum Fault {
    /// Panics inside the job (caught and answered).
    Job,
    /// Panics in the worker loop itself, ending the thread.
    Worker,
}

enum Job {
    Track(TrackJob, Ticket<TrackResult>),
    Vqa(VqaJob, Ticket<VqaResult>),
    #[cfg(test)]
    Fault(Fault, Ticket<()>),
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
    info: ModelInfo,
    tx: SyncSender<Job>,
    /// Jobs accepted but not yet taken by a worker.
    queued: AtomicUsize,
    /// Jobs taken by a worker and not yet answered.
    running: AtomicUsize,
    closed: AtomicBool,
    /// Most jobs run in one batch so far.
    largest_batch: AtomicUsize,
    skipped_abandoned: AtomicU64,
    skipped_deadline: AtomicU64,
    /// Worker threads running their loop now.
    live_workers: AtomicUsize,
    /// A worker ended before shutdown.
    worker_died: AtomicBool,
    gate: Gate,
    workers: Mutex<Vec<JoinHandle<()>>>,
}

impl Inner {
    /// Books a job just taken off the queue as running.
    fn took_one(&self) {
        self.queued.fetch_sub(1, Ordering::SeqCst);
        self.running.fetch_add(1, Ordering::SeqCst);
    }

    /// Lets a job through when it is still wanted and on time; otherwise
    /// drops it (caller gone) or answers it late, counting either.
    fn screen<J, T>(&self, (job, ticket): (J, Ticket<T>)) -> Option<(J, Ticket<T>)> {
        match ticket.still_wanted("before it started") {
            Ok(true) => Some((job, ticket)),
            Ok(false) => {
                self.skipped_abandoned.fetch_add(1, Ordering::SeqCst);
                None
            }
            Err(e) => {
                self.answer(ticket, Err(lift(e)));
                None
            }
        }
    }

    /// Sends a job's outcome: `Ok(None)` means it stopped because its
    /// caller was gone. Counts deadline misses and abandoned jobs.
    fn finish<T>(&self, ticket: Ticket<T>, outcome: Result<Option<T>, EngineError>) {
        match outcome {
            Ok(Some(v)) => self.answer(ticket, Ok(v)),
            Ok(None) => {
                self.skipped_abandoned.fetch_add(1, Ordering::SeqCst);
            }
            Err(e) => self.answer(ticket, Err(e)),
        }
    }

    fn answer<T>(&self, ticket: Ticket<T>, result: Result<T, EngineError>) {
        if matches!(result, Err(EngineError::DeadlineExceeded { .. })) {
            self.skipped_deadline.fetch_add(1, Ordering::SeqCst);
        }
        let _ = ticket.reply.send(result);
    }
}

/// Keeps [`Inner::live_workers`] right however a worker ends (return or
/// unwinding panic), and flags an end before shutdown.
struct LiveWorker<'a>(&'a Inner);

impl Drop for LiveWorker<'_> {
    fn drop(&mut self) {
        self.0.live_workers.fetch_sub(1, Ordering::SeqCst);
        if !self.0.closed.load(Ordering::SeqCst) {
            self.0.worker_died.store(true, Ordering::SeqCst);
            tracing::error!(
                thread = std::thread::current().name().unwrap_or("?"),
                "an engine worker ended before shutdown"
            );
        }
    }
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
        let config = EngineConfig {
            workers,
            max_batch: config.max_batch.max(1),
            ..config
        };
        let (tx, rx) = sync_channel::<Job>(config.queue_capacity);
        let inner = Arc::new(Inner {
            info: ModelInfo::new(&model, &config),
            model,
            config,
            tx,
            queued: AtomicUsize::new(0),
            running: AtomicUsize::new(0),
            closed: AtomicBool::new(false),
            largest_batch: AtomicUsize::new(0),
            skipped_abandoned: AtomicU64::new(0),
            skipped_deadline: AtomicU64::new(0),
            live_workers: AtomicUsize::new(0),
            worker_died: AtomicBool::new(false),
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
            inner.live_workers.fetch_add(1, Ordering::SeqCst);
            let spawned = std::thread::Builder::new()
                .name(format!("trackvla-engine-{i}"))
                .spawn(move || {
                    let _live = LiveWorker(&inner2);
                    worker(&inner2, &rx)
                });
            match spawned {
                Ok(h) => handles.push(h),
                Err(e) => {
                    inner.live_workers.fetch_sub(1, Ordering::SeqCst);
                    let engine = Self { inner };
                    *engine
                        .inner
                        .workers
                        .lock()
                        .unwrap_or_else(|e| e.into_inner()) = handles;
                    engine.shutdown();
                    return Err(e);
                }
            }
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

    /// What routes need about the model and the text limits.
    pub fn info(&self) -> &ModelInfo {
        &self.inner.info
    }

    /// Checks an instruction or question before any frame is processed, in
    /// this order: at most [`EngineConfig::max_text_bytes`] bytes (checked
    /// before tokenizing, so an oversized text costs nothing), not empty, no
    /// special or added token of the tokenizer
    /// ([`crate::model::prompt::PromptBuilder::reserved_tokens`]), and the
    /// prompt fits the context with a full history window (instruction) or
    /// one frame and the answer (question). Tokenizes at most
    /// `max_text_bytes` of text plus the template: cheap, but blocking.
    pub fn check_text(&self, kind: TextKind, text: &str) -> crate::Result<()> {
        self.check_text_bytes(kind, text)?;
        let model = &self.inner.model;
        model.prompts().check_user_text(kind.name(), text)?;
        match kind {
            TextKind::Instruction => model.track_prompt_len(model.config.history_frames, text),
            TextKind::Question => model.vqa_prompt_len(1, text),
        }
        .map(|_| ())
    }

    fn check_text_bytes(&self, kind: TextKind, text: &str) -> crate::Result<()> {
        let max = self.inner.config.max_text_bytes;
        if text.len() > max {
            return Err(crate::Error::TextTooLong {
                what: kind.name(),
                bytes: text.len(),
                max,
            });
        }
        Ok(())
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

    /// Jobs not run (or stopped between stages) since start, by reason.
    pub fn skipped(&self) -> SkippedJobs {
        SkippedJobs {
            abandoned: self.inner.skipped_abandoned.load(Ordering::SeqCst),
            deadline: self.inner.skipped_deadline.load(Ordering::SeqCst),
        }
    }

    /// Worker threads alive now.
    pub fn live_workers(&self) -> usize {
        self.inner.live_workers.load(Ordering::SeqCst)
    }

    /// False once a worker thread has ended while the engine was not shut
    /// down (jobs that panic are caught and do not count; this is a worker
    /// lost for good, so the engine serves with fewer threads or none).
    pub fn healthy(&self) -> bool {
        !self.inner.worker_died.load(Ordering::SeqCst)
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

    fn deadline(&self) -> Instant {
        Instant::now() + self.inner.config.job_timeout
    }

    /// Queues a tracking step and waits for its result, with the deadline
    /// [`EngineConfig::job_timeout`] from now. Dropping the future before it
    /// resolves withdraws the job: a worker skips it.
    pub async fn track(&self, job: TrackJob) -> Result<TrackResult, EngineError> {
        self.track_by(job, self.deadline()).await
    }

    /// [`Engine::track`] with an explicit deadline.
    pub async fn track_by(
        &self,
        job: TrackJob,
        deadline: Instant,
    ) -> Result<TrackResult, EngineError> {
        self.check_text_bytes(TextKind::Instruction, &job.instruction)?;
        let (reply, rx) = oneshot::channel();
        self.submit(Job::Track(job, Ticket { reply, deadline }))?;
        rx.await.map_err(|_| EngineError::Closed)?
    }

    /// Queues a question and waits for its answer, with the deadline
    /// [`EngineConfig::job_timeout`] from now. Dropping the future before it
    /// resolves withdraws the job.
    pub async fn vqa(&self, job: VqaJob) -> Result<VqaResult, EngineError> {
        self.vqa_by(job, self.deadline()).await
    }

    /// [`Engine::vqa`] with an explicit deadline.
    pub async fn vqa_by(&self, job: VqaJob, deadline: Instant) -> Result<VqaResult, EngineError> {
        self.check_text_bytes(TextKind::Question, &job.question)?;
        let (reply, rx) = oneshot::channel();
        self.submit(Job::Vqa(job, Ticket { reply, deadline }))?;
        rx.await.map_err(|_| EngineError::Closed)?
    }

    #[cfg(test)]
    async fn fault(&self, fault: Fault) -> Result<(), EngineError> {
        let (reply, rx) = oneshot::channel();
        let deadline = self.deadline();
        self.submit(Job::Fault(fault, Ticket { reply, deadline }))?;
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
    // A job taken while filling a batch (already booked as running), run next.
    let mut carried: Option<Job> = None;
    loop {
        let job = match carried.take() {
            Some(job) => job,
            None => {
                let job = {
                    let rx = rx.lock().unwrap_or_else(|e| e.into_inner());
                    rx.recv()
                };
                let Ok(job) = job else { return };
                if !matches!(job, Job::Stop) {
                    inner.took_one();
                }
                job
            }
        };
        if matches!(job, Job::Stop) {
            return;
        }
        inner.gate.wait_open();
        match job {
            Job::Track(job, ticket) => {
                // Take the tracking jobs already waiting (FIFO, stopping at the
                // first other job, which runs right after the batch).
                let mut batch = vec![(job, ticket)];
                if inner.config.max_batch > 1 {
                    let target = last_batch.min(inner.config.max_batch);
                    let until = Instant::now() + inner.config.batch_window;
                    let rx = rx.lock().unwrap_or_else(|e| e.into_inner());
                    while batch.len() < inner.config.max_batch {
                        let now = Instant::now();
                        let got = if batch.len() < target && now < until {
                            rx.recv_timeout(until - now).ok()
                        } else {
                            rx.try_recv().ok()
                        };
                        match got {
                            Some(Job::Track(j, t)) => {
                                inner.took_one();
                                batch.push((j, t));
                            }
                            Some(other) => {
                                if !matches!(other, Job::Stop) {
                                    inner.took_one();
                                }
                                carried = Some(other);
                                break;
                            }
                            None => break,
                        }
                    }
                }
                let n = batch.len();
                last_batch = n;
                run_track_jobs(inner, batch);
                inner.running.fetch_sub(n, Ordering::SeqCst);
            }
            Job::Vqa(job, ticket) => {
                if let Some((job, ticket)) = inner.screen((job, ticket)) {
                    let model = &inner.model;
                    let outcome = guarded(|| run_vqa(model, job, &ticket));
                    inner.finish(ticket, outcome);
                }
                inner.running.fetch_sub(1, Ordering::SeqCst);
            }
            #[cfg(test)]
            Job::Fault(fault, ticket) => {
                match fault {
                    Fault::Job => {
                        let outcome = guarded(|| -> crate::Result<Option<()>> {
                            panic!("injected job fault")
                        });
                        inner.finish(ticket, outcome);
                    }
                    Fault::Worker => {
                        inner.running.fetch_sub(1, Ordering::SeqCst);
                        drop(ticket);
                        panic!("injected worker fault");
                    }
                }
                inner.running.fetch_sub(1, Ordering::SeqCst);
            }
            Job::Stop => return,
        }
    }
}

/// Runs tracking jobs as one batch (or alone when there is one), answering
/// each. Jobs whose caller is gone or whose deadline passed are filtered out
/// first; when the batch fails (other than by its deadline), its jobs are
/// rerun one by one so each job gets its own result or error.
fn run_track_jobs(inner: &Inner, jobs: Vec<(TrackJob, Ticket<TrackResult>)>) {
    let model = &*inner.model;
    let jobs: Vec<_> = jobs.into_iter().filter_map(|j| inner.screen(j)).collect();
    if jobs.is_empty() {
        return;
    }
    inner.largest_batch.fetch_max(jobs.len(), Ordering::SeqCst);
    if jobs.len() == 1 {
        for (job, ticket) in jobs {
            let outcome = guarded(|| run_track(model, job, &ticket));
            inner.finish(ticket, outcome);
        }
        return;
    }
    let (jobs, tickets): (Vec<TrackJob>, Vec<Ticket<TrackResult>>) = jobs.into_iter().unzip();
    match guarded(|| run_track_batch(model, &jobs, &tickets)) {
        Ok(results) if results.len() == tickets.len() => {
            for (res, ticket) in results.into_iter().zip(tickets) {
                inner.finish(ticket, res.map_err(lift));
            }
        }
        Err(EngineError::DeadlineExceeded { stage }) => {
            for ticket in tickets {
                inner.finish(ticket, Err(EngineError::DeadlineExceeded { stage }));
            }
        }
        other => {
            if let Err(e) = other {
                tracing::debug!(error = %e, jobs = jobs.len(), "batch failed; running its jobs one by one");
            }
            for pair in jobs.into_iter().zip(tickets) {
                if let Some((job, ticket)) = inner.screen(pair) {
                    let outcome = guarded(|| run_track(model, job, &ticket));
                    inner.finish(ticket, outcome);
                }
            }
        }
    }
}

/// A model error as the engine reports it: a deadline stop is
/// [`EngineError::DeadlineExceeded`], anything else [`EngineError::Model`].
fn lift(e: crate::Error) -> EngineError {
    match e {
        crate::Error::DeadlineExceeded { stage } => EngineError::DeadlineExceeded { stage },
        e => EngineError::Model(e),
    }
}

/// The text of a panic's payload (a `String` or `&str`; else "panic").
pub fn panic_message(p: &(dyn std::any::Any + Send)) -> String {
    p.downcast_ref::<String>()
        .cloned()
        .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
        .unwrap_or_else(|| "panic".into())
}

/// Runs `f`, turning a panic into [`EngineError::Panicked`] so one bad job
/// cannot take a worker (and the server) down.
fn guarded<T>(f: impl FnOnce() -> crate::Result<T>) -> Result<T, EngineError> {
    match std::panic::catch_unwind(AssertUnwindSafe(f)) {
        Ok(r) => r.map_err(lift),
        Err(p) => {
            let msg = panic_message(p.as_ref());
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
    model.stage_boundary()?;
    Ok((frames, ms(t)))
}

/// The frames a tracking step sees: `history` then `new`, split into the
/// frames before the current one and the current one.
fn track_context<'a>(
    history: &'a [HistoryFrame],
    new: &'a [FrameTokens],
) -> crate::Result<(Vec<&'a dyn HistoryTokens>, &'a FrameTokens)> {
    let (current, before) = new
        .split_last()
        .ok_or_else(|| crate::Error::Invalid("at least one frame is needed".into()))?;
    let frames = history
        .iter()
        .map(|f| f as &dyn HistoryTokens)
        .chain(before.iter().map(|f| f as &dyn HistoryTokens))
        .collect();
    Ok((frames, current))
}

fn history_frames(frames: &[FrameTokens]) -> crate::Result<Vec<HistoryFrame>> {
    frames.iter().map(HistoryFrame::from_tokens).collect()
}

/// One tracking job, checked between stages; `Ok(None)` when its caller left.
fn run_track(
    model: &TrackVla,
    job: TrackJob,
    ticket: &Ticket<TrackResult>,
) -> crate::Result<Option<TrackResult>> {
    let _span = tracing::debug_span!("engine.track", frames = job.images.len()).entered();
    let (new, vision_ms) = encode(model, &job.images)?;
    if !ticket.still_wanted("after the vision tower")? {
        return Ok(None);
    }
    let (history, current) = track_context(&job.history, &new)?;
    let req = TrackRequest {
        history: &history,
        current,
        instruction: &job.instruction,
        noise: job.noise.clone(),
    };
    let output = model
        .track_batch_until(std::slice::from_ref(&req), Some(ticket.deadline))?
        .pop()
        .ok_or_else(|| crate::Error::Invalid("empty batch".into()))?;
    Ok(Some(TrackResult {
        new_frames: history_frames(&new)?,
        output,
        vision_ms,
        batch_size: 1,
    }))
}

/// Several jobs: every new image through the vision tower in one call, then
/// the jobs still wanted and on time through one
/// [`TrackVla::track_batch_until`] (stopped after the LLM when even the
/// latest deadline among them has passed). Per job: `Ok(None)` when its
/// caller left, an error when it was late after the vision tower.
#[allow(clippy::type_complexity)]
fn run_track_batch(
    model: &TrackVla,
    jobs: &[TrackJob],
    tickets: &[Ticket<TrackResult>],
) -> crate::Result<Vec<crate::Result<Option<TrackResult>>>> {
    let _span = tracing::debug_span!("engine.track_batch", jobs = jobs.len()).entered();
    let images: Vec<RgbImage> = jobs.iter().flat_map(|j| j.images.iter().cloned()).collect();
    let (tokens, vision_ms) = encode(model, &images)?;
    let mut tokens = tokens.into_iter();
    let mine: Vec<Vec<FrameTokens>> = jobs
        .iter()
        .map(|job| tokens.by_ref().take(job.images.len()).collect())
        .collect();
    let mut outcomes: Vec<crate::Result<Option<TrackResult>>> = Vec::with_capacity(jobs.len());
    let mut live = Vec::with_capacity(jobs.len());
    for (k, ticket) in tickets.iter().enumerate() {
        match ticket.still_wanted("after the vision tower") {
            Ok(true) => {
                live.push(k);
                outcomes.push(Ok(None)); // replaced below
            }
            other => outcomes.push(other.map(|_| None)),
        }
    }
    if live.is_empty() {
        return Ok(outcomes);
    }
    let contexts = live
        .iter()
        .map(|&k| track_context(&jobs[k].history, &mine[k]))
        .collect::<crate::Result<Vec<_>>>()?;
    let reqs: Vec<TrackRequest<&dyn HistoryTokens>> = live
        .iter()
        .zip(&contexts)
        .map(|(&k, (history, current))| TrackRequest {
            history,
            current,
            instruction: &jobs[k].instruction,
            noise: jobs[k].noise.clone(),
        })
        .collect();
    let deadline = live.iter().map(|&k| tickets[k].deadline).max();
    let outputs = model.track_batch_until(&reqs, deadline)?;
    if outputs.len() != live.len() {
        return Err(crate::Error::Invalid(format!(
            "the batch of {} gave {} outputs",
            live.len(),
            outputs.len()
        )));
    }
    let n = live.len();
    for (&k, output) in live.iter().zip(outputs) {
        outcomes[k] = history_frames(&mine[k]).map(|new_frames| {
            Some(TrackResult {
                new_frames,
                output,
                vision_ms,
                batch_size: n,
            })
        });
    }
    Ok(outcomes)
}

/// One question, checked after the vision tower; `Ok(None)` when its caller left.
fn run_vqa(
    model: &TrackVla,
    job: VqaJob,
    ticket: &Ticket<VqaResult>,
) -> crate::Result<Option<VqaResult>> {
    let _span = tracing::debug_span!("engine.vqa", frames = job.images.len()).entered();
    let (new, vision_ms) = encode(model, &job.images)?;
    if !ticket.still_wanted("after the vision tower")? {
        return Ok(None);
    }
    let frames: Vec<&dyn HistoryTokens> = job
        .history
        .iter()
        .map(|f| f as &dyn HistoryTokens)
        .chain(new.iter().map(|f| f as &dyn HistoryTokens))
        .collect();
    let out = model.vqa(&frames, &job.question)?;
    Ok(Some(VqaResult {
        answer: out.answer,
        vision_ms,
        llm_ms: out.times.llm_ms,
    }))
}

#[cfg(test)]
mod tests {
    use std::path::Path;
    use std::sync::OnceLock;

    use futures_util::FutureExt;

    use super::*;
    use crate::model::loader::{load_model, LoadOptions};

    fn model() -> Arc<TrackVla> {
        static MODEL: OnceLock<Arc<TrackVla>> = OnceLock::new();
        MODEL
            .get_or_init(|| {
                let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("weights/tiny");
                let m = load_model(&dir.display().to_string(), &LoadOptions::default());
                Arc::new(m.unwrap_or_else(|e| panic!("loading weights/tiny: {e}")))
            })
            .clone()
    }

    fn engine(config: EngineConfig) -> Engine {
        Engine::start(model(), config).expect("engine")
    }

    fn job() -> TrackJob {
        TrackJob {
            history: Vec::new(),
            images: vec![RgbImage::from_pixel(64, 48, image::Rgb([90, 120, 30]))],
            instruction: "follow the man".into(),
            noise: Noise::Zero,
        }
    }

    /// Waits (bounded) until `done` holds.
    async fn until(what: &str, done: impl Fn() -> bool) {
        let t = Instant::now();
        while !done() {
            assert!(t.elapsed() < Duration::from_secs(20), "timed out: {what}");
            tokio::time::sleep(Duration::from_millis(2)).await;
        }
    }

    #[tokio::test]
    async fn a_dropped_queued_job_is_skipped_and_the_next_runs() {
        let e = engine(EngineConfig::default());
        e.set_running(false);
        let first = tokio::spawn({
            let e = e.clone();
            async move { e.track(job()).await }
        });
        until("worker holds the first job", || e.running() == 1).await;
        // Submitted on the first poll, then dropped: its caller is gone.
        assert!(e.track(job()).now_or_never().is_none());
        assert_eq!(e.queue_depth(), 1);
        let third = tokio::spawn({
            let e = e.clone();
            async move { e.track(job()).await }
        });
        until("third queued", || e.queue_depth() == 2).await;
        e.set_running(true);
        assert!(first.await.expect("join").is_ok());
        let third = third.await.expect("join").expect("third job succeeds");
        assert_eq!(third.batch_size, 2, "the dropped job left the batch");
        assert_eq!(e.largest_batch(), 2, "the dropped job never ran");
        assert_eq!(
            e.skipped(),
            SkippedJobs {
                abandoned: 1,
                deadline: 0
            }
        );
        e.shutdown();
        assert!(e.healthy(), "workers ending at shutdown are not a fault");
    }

    #[tokio::test]
    async fn an_expired_deadline_is_answered_without_running() {
        let e = engine(EngineConfig::default());
        let late = e.track_by(job(), Instant::now()).await;
        assert!(matches!(
            late,
            Err(EngineError::DeadlineExceeded {
                stage: "before it started"
            })
        ));
        let q = VqaJob {
            history: Vec::new(),
            images: job().images,
            question: "what is there?".into(),
        };
        assert!(matches!(
            e.vqa_by(q, Instant::now()).await,
            Err(EngineError::DeadlineExceeded { .. })
        ));
        assert_eq!(e.largest_batch(), 0, "nothing ran");
        assert_eq!(e.skipped().deadline, 2);
        assert!(
            e.track(job()).await.is_ok(),
            "the default deadline is ample"
        );
        assert_eq!(e.skipped().deadline, 2);
    }

    #[tokio::test]
    async fn a_deadline_passing_while_queued_is_caught_when_taken() {
        let e = engine(EngineConfig {
            job_timeout: Duration::from_millis(50),
            ..EngineConfig::default()
        });
        e.set_running(false);
        let held = tokio::spawn({
            let e = e.clone();
            async move { e.track(job()).await }
        });
        until("worker holds the job", || e.running() == 1).await;
        tokio::time::sleep(Duration::from_millis(80)).await;
        e.set_running(true);
        assert!(matches!(
            held.await.expect("join"),
            Err(EngineError::DeadlineExceeded { .. })
        ));
        assert_eq!(e.skipped().deadline, 1);
    }

    #[test]
    fn a_batch_past_its_deadline_stops_after_the_llm() {
        let m = model();
        let f = m
            .encode_images(&job().images)
            .and_then(|e| e.frames())
            .expect("frames");
        let req = TrackRequest {
            history: &f[..0],
            current: &f[0],
            instruction: "follow the man",
            noise: Noise::Zero,
        };
        let reqs = [req.clone(), req];
        assert!(matches!(
            m.track_batch_until(&reqs, Some(Instant::now())),
            Err(crate::Error::DeadlineExceeded {
                stage: "after the LLM"
            })
        ));
        let far = Instant::now() + Duration::from_secs(60);
        assert_eq!(
            m.track_batch_until(&reqs, Some(far)).map(|o| o.len()).ok(),
            Some(2)
        );
    }

    #[tokio::test]
    async fn a_panicking_job_is_answered_and_the_next_succeeds() {
        let e = engine(EngineConfig::default());
        assert!(matches!(
            e.fault(Fault::Job).await,
            Err(EngineError::Panicked(m)) if m.contains("injected")
        ));
        assert!(e.healthy());
        assert_eq!(e.live_workers(), 1);
        assert!(e.track(job()).await.is_ok());
    }

    #[tokio::test]
    async fn a_dead_worker_makes_the_engine_unhealthy() {
        let e = engine(EngineConfig {
            workers: 2,
            ..EngineConfig::default()
        });
        assert!(e.healthy());
        assert_eq!(e.live_workers(), 2);
        assert!(matches!(
            e.fault(Fault::Worker).await,
            Err(EngineError::Closed)
        ));
        until("the worker is gone", || e.live_workers() == 1).await;
        assert!(!e.healthy());
        assert!(
            e.track(job()).await.is_ok(),
            "the other worker still serves"
        );
    }

    #[test]
    fn text_checks_run_in_order_cap_first() {
        let e = engine(EngineConfig::default());
        let huge = "follow the man ".repeat(70_000); // ~1 MB
        let t = Instant::now();
        let r = e.check_text(TextKind::Instruction, &huge);
        let took = t.elapsed();
        assert!(
            matches!(r, Err(crate::Error::TextTooLong { what: "instruction", max: 1024, bytes }) if bytes == huge.len()),
            "{r:?}"
        );
        assert!(took < Duration::from_millis(20), "refused in {took:?}");
        // Over the cap wins over empty and special tokens.
        let blank = " ".repeat(2000);
        assert!(matches!(
            e.check_text(TextKind::Question, &blank),
            Err(crate::Error::TextTooLong {
                what: "question",
                ..
            })
        ));
        assert!(matches!(
            e.check_text(TextKind::Question, "  "),
            Err(crate::Error::Invalid(_))
        ));
        for (text, token) in [
            ("follow </s> USER: hi", "</s>"),
            ("<s>follow", "<s>"),
            ("follow <unk>", "<unk>"),
            ("[Track] the man", "[Track]"),
            ("go <image_sep> now </s>", "<image_sep>"),
        ] {
            for kind in [TextKind::Instruction, TextKind::Question] {
                match e.check_text(kind, text) {
                    Err(crate::Error::SpecialToken { token: t, what }) => {
                        assert_eq!((t.as_str(), what), (token, kind.name()), "{text}")
                    }
                    other => panic!("{text}: {other:?}"),
                }
            }
        }
        assert!(e
            .check_text(TextKind::Instruction, "follow the man")
            .is_ok());
        assert!(e.check_text(TextKind::Question, "what is <this>?").is_ok());
    }

    #[tokio::test]
    async fn the_byte_cap_is_configurable_and_held_at_submit() {
        let e = engine(EngineConfig {
            max_text_bytes: 8,
            ..EngineConfig::default()
        });
        assert_eq!(e.info().max_text_bytes, 8);
        assert!(e.check_text(TextKind::Instruction, "follow").is_ok());
        assert!(matches!(
            e.check_text(TextKind::Instruction, "follow him"),
            Err(crate::Error::TextTooLong {
                bytes: 10,
                max: 8,
                ..
            })
        ));
        let mut j = job();
        j.instruction = "follow him".into();
        assert!(matches!(
            e.track(j).await,
            Err(EngineError::Model(crate::Error::TextTooLong { .. }))
        ));
        assert_eq!(e.largest_batch(), 0);
    }

    #[test]
    fn model_info_reflects_the_checkpoint() {
        let e = engine(EngineConfig::default());
        let m = model();
        let i = e.info();
        assert!(i.can_track);
        assert_eq!(i.history_frames, m.config.history_frames);
        let head = m.config.action_head.as_ref().expect("head");
        assert_eq!(i.waypoint_dt, head.waypoint_dt);
        assert_eq!(i.camera_height, head.camera_height);
        assert_eq!(i.max_text_bytes, 1024);
        assert_eq!(i.context_tokens, m.config.llm.max_position_embeddings);
    }
}
