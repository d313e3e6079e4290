//! Tracking sessions: per-robot state kept between frames.
//!
//! A session keeps the encoded tokens ([`FrameTokens`]) of its last
//! `history_frames` frames, so each frame passes through the vision tower
//! once and the history window slides. Its state sits behind a tokio
//! `Mutex` (FIFO), so frames of one session are answered one at a time, in
//! the order they reach it, while different sessions run concurrently.
//!
//! Limits:
//! - **TTL**: a session unused for `ttl` expires; lookups treat it as
//!   unknown (404) and [`SessionStore::sweep`] frees it. A session with an open
//!   WebSocket stream, or with a frame being processed, never expires.
//! - **Cap**: at most `max_sessions` live sessions. At the cap, creating one
//!   first frees expired sessions; if none expired, creation is refused
//!   ([`SessionError::Full`], HTTP 503 with `Retry-After` = seconds until the
//!   least recently used session would expire). Live sessions are never
//!   evicted to make room: a robot mid-task keeps its history.

use std::collections::{HashMap, VecDeque};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex as StdMutex};
use std::time::{Duration, Instant};

use axum::body::Bytes;
use tokio::sync::Mutex;

use crate::model::{FrameTokens, Noise};

/// What a session tracks with and what it has seen.
pub struct SessionState {
    pub instruction: String,
    /// Noise used for every frame (the CLI's `--seed` / `--zero-noise`).
    pub noise: Noise,
    /// Tokens of the previous frames, oldest first, at most `history_frames`.
    pub history: VecDeque<FrameTokens>,
    /// Index the next answered frame gets (0-based).
    pub next_index: u64,
    /// The last answered frame as sent (JPEG/PNG bytes) and its waypoints,
    /// for `GET …/frames/latest.png`.
    pub last_frame: Option<(Bytes, Vec<[f32; 3]>)>,
}

impl SessionState {
    /// Appends the tokens of an answered frame, keeping at most `max` frames.
    /// Only the coarse tokens are kept: a history frame's fine tokens are
    /// never read again (tracking and VQA see history frames coarse), and
    /// they are 16× the coarse ones (≈ 11 MB per full 7B session).
    pub fn push_frame(&mut self, tokens: FrameTokens, max: usize) {
        let fine = tokens
            .coarse
            .narrow(0, 0, 0)
            .unwrap_or_else(|_| tokens.fine.clone());
        self.history.push_back(FrameTokens {
            coarse: tokens.coarse,
            fine,
        });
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

/// Why a session could not be created.
#[derive(Debug, thiserror::Error)]
pub enum SessionError {
    #[error(
        "the server holds its maximum of {max} sessions; delete one or retry in {retry_after_s} s"
    )]
    Full { max: usize, retry_after_s: u64 },
}

/// All live sessions, with the TTL and the cap.
pub struct SessionStore {
    sessions: StdMutex<HashMap<String, Arc<Session>>>,
    pub ttl: Duration,
    pub max_sessions: usize,
}

impl SessionStore {
    pub fn new(ttl: Duration, max_sessions: usize) -> Self {
        Self {
            sessions: StdMutex::new(HashMap::new()),
            ttl,
            max_sessions,
        }
    }

    fn map(&self) -> std::sync::MutexGuard<'_, HashMap<String, Arc<Session>>> {
        self.sessions.lock().unwrap_or_else(|e| e.into_inner())
    }

    fn expired(&self, s: &Session) -> bool {
        !s.is_active() && s.idle_for() >= self.ttl
    }

    /// Creates a session, freeing expired ones first when at the cap.
    pub fn create(&self, instruction: String, noise: Noise) -> Result<Arc<Session>, SessionError> {
        let mut map = self.map();
        if map.len() >= self.max_sessions {
            map.retain(|_, s| {
                let keep = !self.expired(s);
                if !keep {
                    s.removed.store(true, Ordering::SeqCst);
                }
                keep
            });
        }
        if map.len() >= self.max_sessions {
            let soonest = map
                .values()
                .filter(|s| !s.is_active())
                .map(|s| self.ttl.saturating_sub(s.idle_for()))
                .min()
                .unwrap_or(self.ttl);
            return Err(SessionError::Full {
                max: self.max_sessions,
                retry_after_s: soonest.as_secs_f64().ceil().max(1.0) as u64,
            });
        }
        let id = uuid::Uuid::new_v4().simple().to_string();
        let s = Arc::new(Session {
            id: id.clone(),
            state: Mutex::new(SessionState {
                instruction,
                noise,
                history: VecDeque::new(),
                next_index: 0,
                last_frame: None,
            }),
            last_used: StdMutex::new(Instant::now()),
            active: AtomicUsize::new(0),
            removed: AtomicBool::new(false),
        });
        map.insert(id, s.clone());
        Ok(s)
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
        map.retain(|_, s| {
            let keep = !self.expired(s);
            if !keep {
                s.removed.store(true, Ordering::SeqCst);
            }
            keep
        });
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

    #[test]
    fn history_keeps_coarse_tokens_only_and_slides() {
        let store = SessionStore::new(Duration::from_secs(60), 2);
        let s = store.create("a".into(), Noise::Zero).expect("session");
        let mut st = s.state.try_lock().expect("unlocked");
        let dev = candle_core::Device::Cpu;
        for i in 0..3 {
            let coarse = candle_core::Tensor::full(i as f32, (4, 8), &dev).expect("coarse");
            let fine =
                candle_core::Tensor::ones((64, 8), candle_core::DType::F32, &dev).expect("fine");
            st.push_frame(FrameTokens { coarse, fine }, 2);
        }
        assert_eq!(st.history.len(), 2);
        for (k, f) in st.history.iter().enumerate() {
            assert_eq!(f.coarse.dims(), &[4, 8]);
            assert_eq!(f.fine.dims(), &[0, 8], "fine tokens dropped");
            let v: f32 = f
                .coarse
                .mean_all()
                .and_then(|t| t.to_scalar())
                .expect("value");
            assert_eq!(v, (k + 1) as f32, "oldest frame slid out");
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
