//! Tracking sessions: per-robot state kept between frames.
//!
//! A session keeps the coarse tokens ([`HistoryFrame`]) of its last
//! `history_frames` frames, so each frame passes through the vision tower
//! once and the history window slides. Its state sits behind a tokio
//! `Mutex` (FIFO), so frames of one session are answered one at a time, in
//! the order they reach it, while different sessions run concurrently.
//!
//! Memory: a history frame holds `coarse_grid² × vision.hidden_size` values
//! in storage of its own; for the 7B config (2×2 coarse grid, 1408 wide,
//! 32 frames) a full window is 32 × 4 × 1408 values = 704 KiB in f32
//! (352 KiB in f16).
//!
//! Limits:
//! - **TTL**: a session unused for `ttl` expires; lookups treat it as
//!   unknown (404) and [`SessionStore::sweep`] frees it. A session with an open
//!   WebSocket stream, or with a frame being processed, never expires.
//! - **Cap**: at most `max_sessions` live sessions. At the cap, creating one
//!   first frees expired sessions; if none expired, creation is refused
//!   ([`SessionError::Full`], HTTP 503 with `Retry-After` = seconds until the
//!   least recently used session would expire). Live sessions are never
//!   evicted to make room: a robot mid-task keeps its history. When every
//!   session is in use (none can expire before it goes idle), the store
//!   reports the TTL, a lower bound, with `all_in_use`; the server adds the
//!   time a stream takes to be closed as idle.
//! - **Frame depth**: at most [`SessionStore::max_queued_frames`] frames of
//!   one session may be in flight at once (one being answered plus those
//!   waiting for its lock); [`Session::try_enqueue`] refuses the next at
//!   once ([`SessionError::Busy`]), before it is decoded, so a client that
//!   floods one session cannot pile up frames (and memory) behind its lock.

use std::collections::{HashMap, VecDeque};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex as StdMutex};
use std::time::{Duration, Instant};

use axum::body::Bytes;
use tokio::sync::Mutex;

use crate::model::{HistoryFrame, Noise};

/// What a session tracks with and what it has seen.
pub struct SessionState {
    pub instruction: String,
    /// Noise used for every frame (the CLI's `--seed` / `--zero-noise`).
    pub noise: Noise,
    /// Coarse tokens of the previous frames, oldest first, at most `history_frames`.
    pub history: VecDeque<HistoryFrame>,
    /// Index the next answered frame gets (0-based).
    pub next_index: u64,
    /// The last answered frame as sent (JPEG/PNG bytes) and its waypoints,
    /// for `GET …/frames/latest.png` (kept by the replica that answered it).
    pub last_frame: Option<(Bytes, Vec<[f32; 3]>)>,
    /// The last answered frame's idempotency key and its reply (JSON), so a
    /// frame retried with the same `Idempotency-Key` is answered again
    /// without being counted twice.
    pub last_reply: Option<(String, String)>,
    /// When the session was created (ms since the Unix epoch).
    pub created_ms: u64,
    /// With a shared store: the stored version this copy reflects (0: not
    /// known to be current; the next use reloads it).
    pub version: u64,
    /// With a shared store: this replica answered the session's last frame
    /// and has seen nothing change it since, so while the store is
    /// unreachable this copy is taken as fresh and may go on serving.
    pub answered_here: bool,
    /// With a shared store: the lease token of a commit whose reply was lost
    /// (it may have been stored); the write-back recognises it as ours.
    pub uncertain_commit: Option<String>,
    /// With a shared store: this copy has frames or changes the store has
    /// not seen (answered while it was unreachable); written back later.
    pub unsynced: bool,
}

impl SessionState {
    /// A session that has seen no frame yet.
    pub fn new(instruction: String, noise: Noise) -> Self {
        Self {
            instruction,
            noise,
            history: VecDeque::new(),
            next_index: 0,
            last_frame: None,
            last_reply: None,
            created_ms: crate::store::now_ms(),
            version: 0,
            answered_here: false,
            uncertain_commit: None,
            unsynced: false,
        }
    }
}

impl SessionState {
    /// Appends an answered frame, keeping at most `max` frames.
    pub fn push_frame(&mut self, frame: HistoryFrame, max: usize) {
        self.history.push_back(frame);
        while self.history.len() > max {
            self.history.pop_front();
        }
    }
}

/// One session; shared by its HTTP requests and WebSocket streams.
pub struct Session {
    pub id: String,
    pub state: Mutex<SessionState>,
    last_used: StdMutex<Instant>,
    /// Open WebSocket streams and requests in flight; >0 keeps it alive.
    active: AtomicUsize,
    /// Set when deleted or expired, so holders of the `Arc` see it.
    removed: AtomicBool,
    /// Frames in flight: being answered or waiting for `state`.
    queued_frames: AtomicUsize,
    /// Most frames in flight at once ([`SessionStore::max_queued_frames`]).
    max_queued_frames: usize,
}

impl Session {
    pub fn touch(&self) {
        *self.last_used.lock().unwrap_or_else(|e| e.into_inner()) = Instant::now();
    }
    fn idle_for(&self) -> Duration {
        self.last_used
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .elapsed()
    }
    fn is_active(&self) -> bool {
        self.active.load(Ordering::SeqCst) > 0
    }
    /// Whether the session was deleted or expired.
    pub fn is_removed(&self) -> bool {
        self.removed.load(Ordering::SeqCst)
    }
    /// Frames of this session in flight now.
    pub fn queued_frames(&self) -> usize {
        self.queued_frames.load(Ordering::SeqCst)
    }
    /// Takes a frame slot until the guard drops, or refuses with
    /// [`SessionError::Busy`] when `max_queued_frames` frames are already in
    /// flight. Call it before decoding the frame or waiting for `state`.
    pub fn try_enqueue(self: &Arc<Self>) -> Result<QueuedFrame, SessionError> {
        let max = self.max_queued_frames;
        self.queued_frames
            .fetch_update(Ordering::SeqCst, Ordering::SeqCst, |n| {
                (n < max).then_some(n + 1)
            })
            .map_err(|_| SessionError::Busy {
                id: self.id.clone(),
                max,
            })?;
        Ok(QueuedFrame(self.clone()))
    }
    /// Marks the session in use until the guard drops (no expiry meanwhile).
    pub fn activate(self: &Arc<Self>) -> ActiveGuard {
        self.active.fetch_add(1, Ordering::SeqCst);
        self.touch();
        ActiveGuard(self.clone())
    }
}

/// Keeps a session from expiring while alive; touches it on drop.
pub struct ActiveGuard(Arc<Session>);

impl Drop for ActiveGuard {
    fn drop(&mut self) {
        self.0.touch();
        self.0.active.fetch_sub(1, Ordering::SeqCst);
    }
}

/// A frame slot of a session ([`Session::try_enqueue`]), released on drop.
pub struct QueuedFrame(Arc<Session>);

impl Drop for QueuedFrame {
    fn drop(&mut self) {
        self.0.queued_frames.fetch_sub(1, Ordering::SeqCst);
    }
}

/// Why a session could not be created, or a frame not taken.
#[derive(Debug, thiserror::Error)]
pub enum SessionError {
    #[error("the server holds its maximum of {max} sessions{}; delete one or retry in {retry_after_s} s",
        if *all_in_use { ", all in use (open streams or frames in flight)" } else { "" })]
    Full {
        max: usize,
        /// Whole seconds, rounded up, until the soonest idle session expires;
        /// the TTL when all are in use (`all_in_use`), which none can beat.
        retry_after_s: u64,
        /// No session is idle, so none has a known expiry.
        all_in_use: bool,
    },
    #[error(
        "session `{id}` already has {max} frames in flight; wait for a reply before sending more"
    )]
    Busy { id: String, max: usize },
}

/// A new session id: 32 hex digits, random.
pub fn new_id() -> String {
    uuid::Uuid::new_v4().simple().to_string()
}

/// Whole seconds of `d`, rounded up, at least 1 (a `Retry-After` of 0 would
/// invite an immediate retry that fails the same way).
pub fn ceil_secs(d: Duration) -> u64 {
    let s = d.as_secs() + u64::from(d.subsec_nanos() > 0);
    s.max(1)
}

/// All live sessions, with the TTL and the caps.
pub struct SessionStore {
    sessions: StdMutex<HashMap<String, Arc<Session>>>,
    pub ttl: Duration,
    pub max_sessions: usize,
    /// Most frames of one session in flight at once (default 2: one being
    /// answered, one waiting); read when a session is created.
    pub max_queued_frames: usize,
}

impl SessionStore {
    /// A store with [`SessionStore::max_queued_frames`] = 2.
    pub fn new(ttl: Duration, max_sessions: usize) -> Self {
        Self {
            sessions: StdMutex::new(HashMap::new()),
            ttl,
            max_sessions,
            max_queued_frames: 2,
        }
    }

    fn map(&self) -> std::sync::MutexGuard<'_, HashMap<String, Arc<Session>>> {
        self.sessions.lock().unwrap_or_else(|e| e.into_inner())
    }

    fn expired(&self, s: &Session) -> bool {
        !s.is_active() && s.idle_for() >= self.ttl
    }

    /// Drops the expired sessions of `map`, marking each removed.
    fn free_expired(&self, map: &mut HashMap<String, Arc<Session>>) {
        map.retain(|_, s| {
            let keep = !self.expired(s);
            if !keep {
                s.removed.store(true, Ordering::SeqCst);
            }
            keep
        });
    }

    /// Creates a session, freeing expired ones first when at the cap.
    pub fn create(&self, instruction: String, noise: Noise) -> Result<Arc<Session>, SessionError> {
        let mut map = self.map();
        if map.len() >= self.max_sessions {
            self.free_expired(&mut map);
        }
        if map.len() >= self.max_sessions {
            // Sessions in use cannot expire before they go idle, so only idle
            // ones give a known wait.
            let soonest = map
                .values()
                .filter(|s| !s.is_active())
                .map(|s| self.ttl.saturating_sub(s.idle_for()))
                .min();
            return Err(SessionError::Full {
                max: self.max_sessions,
                retry_after_s: ceil_secs(soonest.unwrap_or(self.ttl)),
                all_in_use: soonest.is_none(),
            });
        }
        let id = new_id();
        let s = self.session(id.clone(), SessionState::new(instruction, noise));
        map.insert(id, s.clone());
        Ok(s)
    }

    fn session(&self, id: String, state: SessionState) -> Arc<Session> {
        Arc::new(Session {
            id,
            state: Mutex::new(state),
            last_used: StdMutex::new(Instant::now()),
            active: AtomicUsize::new(0),
            removed: AtomicBool::new(false),
            queued_frames: AtomicUsize::new(0),
            max_queued_frames: self.max_queued_frames.max(1),
        })
    }

    /// Caches session `id` with `state` (created in, or loaded from, a shared
    /// store, which enforces the fleet-wide cap). Expired sessions are freed
    /// first; a copy already cached is returned instead (two requests loading
    /// the same session at once keep one copy).
    pub fn insert(&self, id: &str, state: SessionState) -> Arc<Session> {
        let mut map = self.map();
        if map.len() >= self.max_sessions {
            self.free_expired(&mut map);
        }
        if let Some(s) = map.get(id).filter(|s| !self.expired(s)) {
            return s.clone();
        }
        let s = self.session(id.to_string(), state);
        if let Some(old) = map.insert(id.to_string(), s.clone()) {
            old.removed.store(true, Ordering::SeqCst);
        }
        s
    }

    /// Sessions held here that are in use (open streams, frames in flight).
    pub fn active_ids(&self) -> Vec<String> {
        self.map()
            .values()
            .filter(|s| s.is_active())
            .map(|s| s.id.clone())
            .collect()
    }

    /// Every session held here (expired ones not yet swept included).
    pub fn all(&self) -> Vec<Arc<Session>> {
        self.map().values().cloned().collect()
    }

    /// The live session `id`; `None` if unknown or expired (an expired one is
    /// removed here).
    pub fn get(&self, id: &str) -> Option<Arc<Session>> {
        let mut map = self.map();
        let s = map.get(id)?.clone();
        if self.expired(&s) {
            map.remove(id);
            s.removed.store(true, Ordering::SeqCst);
            return None;
        }
        s.touch();
        Some(s)
    }

    /// Removes session `id`; false if it was unknown or expired.
    pub fn remove(&self, id: &str) -> bool {
        let Some(s) = self.map().remove(id) else {
            return false;
        };
        s.removed.store(true, Ordering::SeqCst);
        !self.expired(&s)
    }

    /// Frees every expired session; returns how many.
    pub fn sweep(&self) -> usize {
        let mut map = self.map();
        let before = map.len();
        self.free_expired(&mut map);
        before - map.len()
    }

    /// Number of sessions held (expired ones not yet swept included).
    pub fn len(&self) -> usize {
        self.map().len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Values held by the storage behind `t` (CPU, f32).
    fn storage_len(t: &candle_core::Tensor) -> usize {
        let (storage, _) = t.storage_and_layout();
        match &*storage {
            candle_core::Storage::Cpu(c) => c.as_slice::<f32>().map_or(0, |v| v.len()),
            _ => 0,
        }
    }

    #[test]
    fn history_frames_own_their_storage_and_slide() {
        let store = SessionStore::new(Duration::from_secs(60), 2);
        let s = store.create("a".into(), Noise::Zero).expect("session");
        let mut st = s.state.try_lock().expect("unlocked");
        let dev = candle_core::Device::Cpu;
        // As the vision tower returns them: 3 frames of one batch `(8, 4, 8)`,
        // each a view into the whole batch tensor.
        let batch = candle_core::Tensor::arange(0f32, 8.0, &dev)
            .and_then(|t| t.reshape((8, 1, 1)))
            .and_then(|t| t.broadcast_as((8, 4, 8)))
            .and_then(|t| t.contiguous())
            .expect("batch");
        for i in 0..3 {
            let view = batch.get(i).expect("view");
            assert_eq!(storage_len(&view), 8 * 4 * 8, "a view pins the batch");
            st.push_frame(HistoryFrame::new(&view).expect("frame"), 2);
        }
        drop(batch);
        assert_eq!(st.history.len(), 2);
        for (k, f) in st.history.iter().enumerate() {
            assert_eq!(f.coarse().dims(), &[4, 8]);
            assert_eq!(
                storage_len(f.coarse()),
                4 * 8,
                "own storage, not the batch's"
            );
            assert_eq!(f.coarse().layout().start_offset(), 0);
            let v: f32 = f
                .coarse()
                .mean_all()
                .and_then(|t| t.to_scalar())
                .expect("value");
            assert_eq!(v, (k + 1) as f32, "oldest frame slid out");
        }
    }

    #[test]
    fn frame_depth_refuses_beyond_the_cap_until_a_slot_frees() {
        let mut store = SessionStore::new(Duration::from_secs(60), 2);
        store.max_queued_frames = 2;
        let s = store.create("a".into(), Noise::Zero).expect("session");
        let first = s.try_enqueue().expect("slot 1");
        let second = s.try_enqueue().expect("slot 2");
        assert!(matches!(
            s.try_enqueue(),
            Err(SessionError::Busy { max: 2, .. })
        ));
        assert_eq!(s.queued_frames(), 2, "a refusal takes no slot");
        drop(first);
        let third = s.try_enqueue().expect("a freed slot is reusable");
        drop((second, third));
        assert_eq!(s.queued_frames(), 0);
    }

    #[test]
    fn full_retry_after_rounds_up() {
        let store = SessionStore::new(Duration::from_millis(2500), 1);
        assert!(store.create("a".into(), Noise::Zero).is_ok());
        match store.create("b".into(), Noise::Zero) {
            // ~2.49 s left: 3, never 2.
            Err(SessionError::Full {
                retry_after_s,
                all_in_use,
                ..
            }) => {
                assert_eq!(retry_after_s, 3);
                assert!(!all_in_use);
            }
            _ => panic!("expected Full"),
        }
        assert_eq!(ceil_secs(Duration::from_millis(1001)), 2);
        assert_eq!(ceil_secs(Duration::from_secs(2)), 2);
        assert_eq!(ceil_secs(Duration::ZERO), 1);
    }

    #[test]
    fn full_with_every_session_in_use_says_so() {
        let store = SessionStore::new(Duration::from_millis(1500), 2);
        let a = store.create("a".into(), Noise::Zero).expect("a");
        let b = store.create("b".into(), Noise::Zero).expect("b");
        let _ga = a.activate();
        let gb = b.activate();
        let err = store.create("c".into(), Noise::Zero).err();
        match &err {
            Some(SessionError::Full {
                retry_after_s,
                all_in_use,
                ..
            }) => {
                assert_eq!(*retry_after_s, 2, "the TTL, rounded up");
                assert!(*all_in_use);
            }
            _ => panic!("expected Full"),
        }
        assert!(err
            .map(|e| e.to_string())
            .unwrap_or_default()
            .contains("all in use"));
        // With one idle again, its expiry is the wait and no longer "all in use".
        drop(gb);
        match store.create("c".into(), Noise::Zero) {
            Err(
                e @ SessionError::Full {
                    all_in_use: false, ..
                },
            ) => {
                assert!(!e.to_string().contains("all in use"));
            }
            _ => panic!("expected Full with an idle session"),
        }
    }

    #[test]
    fn cap_refuses_then_frees_expired() {
        let store = SessionStore::new(Duration::from_millis(50), 2);
        let a = store.create("a".into(), Noise::Zero).map(|s| s.id.clone());
        assert!(a.is_ok());
        assert!(store.create("b".into(), Noise::Zero).is_ok());
        assert!(matches!(
            store.create("c".into(), Noise::Zero),
            Err(SessionError::Full { max: 2, .. })
        ));
        std::thread::sleep(Duration::from_millis(80));
        assert!(store.create("d".into(), Noise::Zero).is_ok());
        assert_eq!(store.len(), 1);
    }

    #[test]
    fn active_session_does_not_expire() {
        let store = SessionStore::new(Duration::from_millis(20), 4);
        let s = store.create("a".into(), Noise::Zero).ok();
        let s = s.as_ref().map(|s| s.activate());
        std::thread::sleep(Duration::from_millis(40));
        assert_eq!(store.sweep(), 0);
        drop(s);
        std::thread::sleep(Duration::from_millis(40));
        assert_eq!(store.sweep(), 1);
    }
}
