//! Sessions of a fleet: this replica's copies kept in step with the shared
//! store ([`crate::store`]), when `--session-store` is given; without one,
//! every function here acts on the in-memory sessions alone.
//!
//! A replica's copy of a session is a cache. A frame takes the session's
//! lease and the stored version in one round trip, reloads the session only
//! when the version moved (another replica answered a frame or changed the
//! instruction), and writes the new frame's tokens through when it commits.
//!
//! When the store cannot be reached, a replica goes on serving the sessions
//! whose last frame it answered itself (its copy is then taken as fresh),
//! issuing their frame indices locally; their state is written back when the
//! store answers again (probed every [`PROBE_EVERY`]). Every other session
//! gets 503 `store_unavailable` with `Retry-After`, never a 404 or a fresh
//! history. `/healthz` says `degraded` meanwhile.

use std::collections::HashSet;
use std::future::Future;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex as StdMutex};
use std::time::{Duration, Instant};

use axum::http::StatusCode;

use super::error::ApiError;
use super::AppState;
use crate::model::{HistoryFrame, Noise};
use crate::session::{ceil_secs, new_id, Session, SessionError, SessionState};
use crate::store::{
    self, Begin, Commit, Created, NewFrame, Snapshot, Store, StoreError, WriteBack,
};

/// How often an unreachable store is probed (and pending write-backs tried).
pub const PROBE_EVERY: Duration = Duration::from_millis(250);
/// How often a reachable store is probed while no request uses it, so an
/// idle replica notices an outage (and `/healthz` says so).
const IDLE_PROBE_EVERY: Duration = Duration::from_secs(2);
/// `Retry-After` of a request refused because the store is unreachable.
const STORE_RETRY_S: u64 = 1;

/// This replica's link to the shared store, with what it knows of its health.
pub(crate) struct Fleet {
    store: Store,
    /// Set when a call fails to reach the store (and until the first
    /// successful one); cleared by the next success.
    unreachable: AtomicBool,
    /// Why, for the log's readers; `/healthz` says only that it is unreachable.
    reason: StdMutex<String>,
    /// Sessions answered while the store was unreachable, to write back.
    pending: StdMutex<HashSet<String>>,
}

impl Fleet {
    pub(crate) fn new(store: Store) -> Self {
        Self {
            store,
            unreachable: AtomicBool::new(true),
            reason: StdMutex::new("the session store has not answered yet".into()),
            pending: StdMutex::new(HashSet::new()),
        }
    }
    fn pending(&self) -> std::sync::MutexGuard<'_, HashSet<String>> {
        self.pending.lock().unwrap_or_else(|e| e.into_inner())
    }
    fn is_unreachable(&self) -> bool {
        self.unreachable.load(Ordering::SeqCst)
    }
    /// Why the replica is degraded, if it is: the store unreachable, or
    /// sessions answered meanwhile not yet written back.
    pub(crate) fn degraded(&self) -> Option<String> {
        if self.is_unreachable() {
            let r = self.reason.lock().unwrap_or_else(|e| e.into_inner());
            return Some(r.clone());
        }
        let n = self.pending().len();
        (n > 0).then(|| format!("{n} sessions answered while the session store was unreachable are not yet written back"))
    }
}

/// Runs one store call: timed, and its failure counted and remembered.
async fn call<T>(
    state: &AppState,
    fleet: &Fleet,
    op: &'static str,
    fut: impl Future<Output = Result<T, StoreError>>,
) -> Result<T, StoreError> {
    let t = Instant::now();
    let r = fut.await;
    let m = state.metrics();
    m.store_seconds
        .with_label_values(&[op])
        .observe(t.elapsed().as_secs_f64());
    match &r {
        Ok(_) => {
            fleet.unreachable.store(false, Ordering::SeqCst);
        }
        Err(e) => {
            m.store_errors.with_label_values(&[op]).inc();
            if matches!(e, StoreError::Unavailable(_)) {
                *fleet.reason.lock().unwrap_or_else(|e| e.into_inner()) =
                    "the session store is unreachable (the replica's log says why)".into();
                fleet.unreachable.store(true, Ordering::SeqCst);
            }
            tracing::warn!(op, error = %e, "session store call failed");
        }
    }
    m.store_degraded.set(i64::from(fleet.degraded().is_some()));
    r
}

/// A store failure as a reply: 503 when it cannot be reached (details stay
/// in the log), 500 when it answered something unreadable.
fn store_error(e: &StoreError) -> ApiError {
    match e {
        StoreError::Unavailable(_) => ApiError::new(
            StatusCode::SERVICE_UNAVAILABLE,
            "store_unavailable",
            "the session store is unreachable and this replica holds no copy of the session known to be current; retry shortly",
        )
        .with_retry_after(STORE_RETRY_S),
        other => ApiError::internal(other.to_string()),
    }
}

fn conflict(id: &str, why: &str) -> ApiError {
    ApiError::new(
        StatusCode::SERVICE_UNAVAILABLE,
        "session_conflict",
        format!("session `{id}`: {why}; the frame was not counted, send it again"),
    )
    .with_retry_after(1)
}

/// A session's copy brought up to a stored one.
fn apply(st: &mut SessionState, s: store::StoredSession) {
    st.instruction = s.instruction;
    st.noise = s.noise;
    st.history = s.history.into();
    st.next_index = s.next_index;
    st.last_reply = s.last_reply;
    st.created_ms = s.created_ms;
    st.version = s.version;
    st.answered_here = false;
    st.uncertain_commit = None;
    st.unsynced = false;
}

/// Loads session `id` into `st`; false if the store no longer has it.
async fn reload(
    state: &AppState,
    fleet: &Fleet,
    id: &str,
    st: &mut SessionState,
) -> Result<bool, StoreError> {
    let model = state.engine().model();
    let (dtype, device) = (model.dtype(), model.device().clone());
    let window = state.engine().info().history_frames;
    let loaded = call(state, fleet, "load", fleet.store.load(id, dtype, &device)).await?;
    let Some(mut s) = loaded else {
        return Ok(false);
    };
    let extra = s.history.len().saturating_sub(window);
    s.history.drain(..extra);
    apply(st, s);
    state.metrics().sessions_loaded.inc();
    Ok(true)
}

/// Creates a session: in the store when there is one (the cap is then
/// fleet-wide), else here.
pub(crate) async fn create(
    state: &AppState,
    instruction: String,
    noise: Noise,
) -> Result<Arc<Session>, ApiError> {
    let Some(fleet) = state.fleet() else {
        return state
            .sessions()
            .create(instruction, noise)
            .map_err(|e| full_error(state, e));
    };
    let id = new_id();
    let mut st = SessionState::new(instruction, noise);
    let made = call(
        state,
        fleet,
        "create",
        fleet
            .store
            .create(&id, &st.instruction, &st.noise, st.created_ms),
    )
    .await
    .map_err(|e| store_error(&e))?;
    match made {
        Created::Yes => {
            // Not `answered_here`: only a frame answered here makes this copy
            // the one to trust while the store is unreachable.
            st.version = 1;
            Ok(state.sessions().insert(&id, st))
        }
        Created::Full { retry_after } => Err(ApiError::from(SessionError::Full {
            max: fleet.store.config().max_sessions,
            retry_after_s: ceil_secs(retry_after),
            all_in_use: false,
        })),
    }
}

/// A refused creation as a reply.
fn full_error(state: &AppState, e: SessionError) -> ApiError {
    match e {
        // Every session has a stream or a frame in flight: none can expire
        // before a stream goes quiet (the idle timeout) and then idles a TTL.
        SessionError::Full {
            all_in_use: true,
            max,
            ..
        } => {
            let wait = state.config().ws_idle_timeout + state.config().session_ttl;
            let secs = wait.as_secs_f64().ceil() as u64;
            ApiError::new(
                StatusCode::SERVICE_UNAVAILABLE,
                "session_limit",
                format!("all {max} sessions are in use (open streams or frames in flight); none can expire within {secs} s; delete one or retry then"),
            )
            .with_retry_after(secs)
        }
        e => ApiError::from(e),
    }
}

/// Whether `id` can be a session id (32 lowercase hex digits, as made by
/// [`new_id`]): anything else is unknown without asking the store.
fn is_session_id(id: &str) -> bool {
    id.len() == 32 && id.bytes().all(|b| matches!(b, b'0'..=b'9' | b'a'..=b'f'))
}

/// Session `id`: this replica's copy, else loaded from the store; 404 when
/// unknown or expired, 503 when the store cannot say.
pub(crate) async fn find(state: &AppState, id: &str) -> Result<Arc<Session>, ApiError> {
    if !is_session_id(id) {
        return Err(ApiError::session_not_found(id));
    }
    if let Some(s) = state.sessions().get(id) {
        return Ok(s);
    }
    let Some(fleet) = state.fleet() else {
        return Err(ApiError::session_not_found(id));
    };
    let mut st = SessionState::new(String::new(), Noise::Zero);
    match reload(state, fleet, id, &mut st).await {
        Ok(true) => {
            state
                .metrics()
                .session_cache
                .with_label_values(&["miss"])
                .inc();
            Ok(state.sessions().insert(id, st))
        }
        Ok(false) => Err(ApiError::session_not_found(id)),
        Err(e) => Err(store_error(&e)),
    }
}

/// Deletes session `id` everywhere; false if it was unknown or expired.
/// With a store, the store goes first: while it is unreachable nothing is
/// deleted (503), here either.
pub(crate) async fn delete(state: &AppState, id: &str) -> Result<bool, ApiError> {
    let Some(fleet) = state.fleet() else {
        return Ok(state.sessions().remove(id));
    };
    let stored = call(state, fleet, "delete", fleet.store.delete(id))
        .await
        .map_err(|e| store_error(&e))?;
    fleet.pending().remove(id);
    let here = state.sessions().remove(id);
    Ok(stored || here)
}

/// How a frame of a session goes ahead ([`begin_frame`]).
pub(crate) enum Step {
    /// No store: this process's copy is the session.
    Local,
    /// The store's lease is held with `token`, last confirmed at `since`;
    /// the copy is current.
    Leased { token: String, since: Instant },
    /// The store is unreachable and this replica's copy is taken as fresh.
    Offline,
    /// The frame with this idempotency key was answered before: its reply.
    Replay(String),
}

/// Frees a frame's lease in the store when dropped before its commit did (a
/// failed frame, or a client that went away mid-frame), so the session is not
/// held up fleet-wide until the lease expires.
pub(crate) struct LeaseGuard {
    state: AppState,
    id: String,
    token: Option<String>,
}

impl LeaseGuard {
    pub(crate) fn new(state: &AppState, id: &str, step: &Step) -> Self {
        let mut g = Self::held(state, id, "");
        g.token = match step {
            Step::Leased { token, .. } => Some(token.clone()),
            _ => None,
        };
        g
    }
    /// A guard of the lease `token` of session `id`.
    fn held(state: &AppState, id: &str, token: &str) -> Self {
        Self {
            state: state.clone(),
            id: id.to_string(),
            token: Some(token.to_string()),
        }
    }
    fn disarm(&mut self) {
        self.token = None;
    }
}

impl Drop for LeaseGuard {
    fn drop(&mut self) {
        let Some(token) = self.token.take() else {
            return;
        };
        let (state, id) = (self.state.clone(), std::mem::take(&mut self.id));
        if let Ok(rt) = tokio::runtime::Handle::try_current() {
            rt.spawn(async move {
                if let Some(fleet) = state.fleet() {
                    let _ = call(&state, fleet, "release", fleet.store.release(&id, &token)).await;
                }
            });
        }
    }
}

/// Gets `st` ready for a frame of `session`: with a store, takes the
/// session's lease (waiting while another replica answers one of its
/// frames, up to the job timeout), writes back what was answered here while
/// the store was unreachable, and reloads the copy if the store moved.
pub(crate) async fn begin_frame(
    state: &AppState,
    session: &Session,
    st: &mut SessionState,
    key: Option<&str>,
) -> Result<Step, ApiError> {
    let local_replay = |st: &SessionState| {
        key.and_then(|k| {
            st.last_reply
                .as_ref()
                .filter(|(last, _)| last == k)
                .map(|(_, r)| Step::Replay(r.clone()))
        })
    };
    let Some(fleet) = state.fleet() else {
        return Ok(local_replay(st).unwrap_or(Step::Local));
    };
    let id = session.id.as_str();
    if fleet.is_unreachable() && st.answered_here {
        // Known down: do not make the robot wait for a timeout per frame.
        return Ok(local_replay(st).unwrap_or(Step::Offline));
    }
    let token = new_id();
    let give_up = Instant::now() + state.config().engine.job_timeout;
    let cache = state.metrics().session_cache.clone();
    loop {
        let since = Instant::now();
        let began = call(
            state,
            fleet,
            "begin",
            fleet.store.begin(id, &token, key, store::now_ms()),
        )
        .await;
        let version = match began {
            Err(StoreError::Unavailable(_)) if st.answered_here => {
                return Ok(local_replay(st).unwrap_or(Step::Offline));
            }
            Err(e) => return Err(store_error(&e)),
            Ok(Begin::Gone) if st.unsynced => {
                // The store lost it (restarted empty, or it expired) while
                // this copy holds frames it has not seen: recreate it, then
                // begin again. A deleted session stays deleted (tombstone).
                match write_back(state, fleet, id, st, &token).await {
                    Ok(WriteBack::Done(_)) => continue,
                    Ok(WriteBack::Busy) => {
                        tokio::time::sleep(Duration::from_millis(10)).await;
                        continue;
                    }
                    Ok(WriteBack::Conflict) => {
                        state.sessions().remove(id);
                        return Err(ApiError::session_not_found(id));
                    }
                    Err(e) => return Err(store_error(&e)),
                }
            }
            Ok(Begin::Gone) => {
                state.sessions().remove(id);
                return Err(ApiError::session_not_found(id));
            }
            Ok(Begin::Replay(reply)) => return Ok(Step::Replay(reply)),
            Ok(Begin::Busy { wait }) => {
                // Another replica is answering a frame: this copy is stale.
                st.answered_here = false;
                if Instant::now() >= give_up {
                    return Err(ApiError::new(
                        StatusCode::SERVICE_UNAVAILABLE,
                        "session_busy",
                        format!("session `{id}` is answering a frame on another replica; retry"),
                    )
                    .with_retry_after(1));
                }
                let nap = wait.clamp(Duration::from_millis(2), Duration::from_millis(20));
                tokio::time::sleep(nap).await;
                continue;
            }
            Ok(Begin::Ready { version }) => version,
        };
        // The lease is ours from here: a failure must free it.
        let mut guard = LeaseGuard::held(state, id, &token);
        if st.unsynced {
            // Frames answered here while the store was down: store them
            // before this one, unless another replica moved the session on.
            match write_back(state, fleet, id, st, &token).await {
                Ok(WriteBack::Done(_)) => {
                    cache.with_label_values(&["hit"]).inc();
                    guard.disarm();
                    return Ok(Step::Leased { token, since });
                }
                Ok(WriteBack::Conflict | WriteBack::Busy) => {}
                Err(e) => return Err(store_error(&e)),
            }
        } else if version == st.version {
            cache.with_label_values(&["hit"]).inc();
            guard.disarm();
            return Ok(Step::Leased { token, since });
        }
        cache.with_label_values(&["miss"]).inc();
        return match reload(state, fleet, id, st).await {
            Ok(true) => {
                guard.disarm();
                Ok(Step::Leased { token, since })
            }
            Ok(false) => {
                state.sessions().remove(id);
                Err(ApiError::session_not_found(id))
            }
            Err(e) => Err(store_error(&e)),
        };
    }
}

/// Runs `work` (a frame's model step) while renewing the step's lease →
/// its result and when the lease was last confirmed ours. A lease found lost
/// stops the frame (503 `session_conflict`, not counted).
pub(crate) async fn holding<T>(
    state: &AppState,
    id: &str,
    step: &Step,
    work: impl Future<Output = Result<T, ApiError>>,
) -> Result<(T, Instant), ApiError> {
    let (Some(fleet), Step::Leased { token, since }) = (state.fleet(), step) else {
        return Ok((work.await?, Instant::now()));
    };
    let mut confirmed = *since;
    let every = (fleet.store.config().lease / 3).max(Duration::from_millis(10));
    let mut tick = tokio::time::interval_at(tokio::time::Instant::now() + every, every);
    tokio::pin!(work);
    loop {
        tokio::select! {
            r = &mut work => return Ok((r?, confirmed)),
            _ = tick.tick() => {
                let asked = Instant::now();
                match call(state, fleet, "renew", fleet.store.renew(id, token)).await {
                    Ok(true) => confirmed = asked,
                    Ok(false) => return Err(conflict(id, "the frame's lease expired and another replica may have answered one since")),
                    // Unknown: the commit decides (below).
                    Err(_) => {}
                }
            }
        }
    }
}

/// A frame's result, to commit ([`commit_frame`]).
pub(crate) struct Answered<'a> {
    /// The frame's history tokens.
    pub tokens: &'a HistoryFrame,
    /// Its idempotency key and reply JSON.
    pub reply: Option<(&'a str, &'a str)>,
    /// When its lease was last confirmed ours ([`holding`]).
    pub confirmed: Instant,
}

/// Records a frame answered under `step`: with a store, commits its tokens
/// (and reply) under the lease; if the store has become unreachable and the
/// lease was ours moments ago, keeps it here to write back. Call before
/// applying the frame to `st`; on an error the frame must not count.
pub(crate) async fn commit_frame(
    state: &AppState,
    session: &Session,
    st: &mut SessionState,
    step: &Step,
    lease: &mut LeaseGuard,
    answered: Answered<'_>,
) -> Result<(), ApiError> {
    let Answered {
        tokens,
        reply,
        confirmed,
    } = answered;
    let Some(fleet) = state.fleet() else {
        return Ok(());
    };
    let id = session.id.as_str();
    let token = match step {
        Step::Local | Step::Replay(_) => return Ok(()),
        Step::Offline => {
            keep_for_write_back(fleet, id, st, None);
            return Ok(());
        }
        Step::Leased { token, .. } => token,
    };
    let frame = NewFrame {
        token,
        expected_version: st.version,
        next_index: st.next_index + 1,
        tokens,
        reply,
    };
    match call(state, fleet, "commit", fleet.store.commit(id, frame)).await {
        Ok(Commit::Done { version, clean }) => {
            lease.disarm();
            st.version = if clean { version } else { 0 };
            st.answered_here = clean;
            Ok(())
        }
        Ok(Commit::Lost) => {
            lease.disarm();
            st.version = 0;
            st.answered_here = false;
            Err(conflict(
                id,
                "the frame outlived its lease and another replica may have answered one since",
            ))
        }
        Ok(Commit::Gone) => {
            lease.disarm();
            state.sessions().remove(id);
            Err(ApiError::session_not_found(id))
        }
        // Nothing else writes under a lease that was ours within its
        // lifetime, so the copy is fresh: the frame counts here and is
        // written back later (the commit may even have been stored: its
        // token lets the write-back know its own write).
        Err(_) if confirmed.elapsed() < fleet.store.config().lease => {
            keep_for_write_back(fleet, id, st, Some(token.clone()));
            Ok(())
        }
        Err(e) => {
            st.version = 0;
            st.answered_here = false;
            Err(store_error(&e))
        }
    }
}

fn keep_for_write_back(fleet: &Fleet, id: &str, st: &mut SessionState, commit: Option<String>) {
    st.unsynced = true;
    st.answered_here = true;
    if commit.is_some() {
        st.uncertain_commit = commit;
    }
    fleet.pending().insert(id.to_string());
}

/// Brings `st` up to the stored session before a read (a VQA over its
/// history); served from the copy when the store is unreachable and the copy
/// is taken as fresh.
pub(crate) async fn refresh(
    state: &AppState,
    session: &Session,
    st: &mut SessionState,
) -> Result<(), ApiError> {
    let Some(fleet) = state.fleet() else {
        return Ok(());
    };
    let id = session.id.as_str();
    if st.unsynced || (fleet.is_unreachable() && st.answered_here) {
        return Ok(());
    }
    let cache = state.metrics().session_cache.clone();
    match call(state, fleet, "version", fleet.store.version(id)).await {
        Ok(Some(v)) if v == st.version => {
            cache.with_label_values(&["hit"]).inc();
            Ok(())
        }
        Ok(Some(_)) => {
            cache.with_label_values(&["miss"]).inc();
            match reload(state, fleet, id, st).await {
                Ok(true) => Ok(()),
                Ok(false) => Err(ApiError::session_not_found(id)),
                Err(e) => Err(store_error(&e)),
            }
        }
        Ok(None) => {
            state.sessions().remove(id);
            Err(ApiError::session_not_found(id))
        }
        Err(StoreError::Unavailable(_)) if st.answered_here => Ok(()),
        Err(e) => Err(store_error(&e)),
    }
}

/// Changes a session's instruction, from its next frame on, fleet-wide.
pub(crate) async fn set_instruction(
    state: &AppState,
    session: &Session,
    instruction: String,
) -> Result<(), ApiError> {
    let mut st = session.state.lock().await;
    let Some(fleet) = state.fleet() else {
        st.instruction = instruction;
        return Ok(());
    };
    let id = session.id.as_str();
    match call(
        state,
        fleet,
        "set_instruction",
        fleet.store.set_instruction(id, &instruction),
    )
    .await
    {
        Ok(Some(v)) => {
            // Current only if nothing else moved it in between.
            if v == st.version + 1 {
                st.version = v;
            } else {
                st.version = 0;
                st.answered_here = false;
            }
            st.instruction = instruction;
            Ok(())
        }
        Ok(None) => {
            state.sessions().remove(id);
            Err(ApiError::session_not_found(id))
        }
        Err(StoreError::Unavailable(_)) if st.answered_here => {
            st.instruction = instruction;
            keep_for_write_back(fleet, id, &mut st, None);
            Ok(())
        }
        Err(e) => Err(store_error(&e)),
    }
}

/// Writes `st` back (it holds what the store has not seen) under `token`.
async fn write_back(
    state: &AppState,
    fleet: &Fleet,
    id: &str,
    st: &mut SessionState,
    token: &str,
) -> Result<WriteBack, StoreError> {
    let snap = Snapshot {
        seen_version: st.version,
        token,
        uncertain_commit: st.uncertain_commit.as_deref(),
        instruction: &st.instruction,
        noise: &st.noise,
        created_ms: st.created_ms,
        next_index: st.next_index,
        last_reply: st.last_reply.as_ref(),
        history: st.history.iter().collect(),
    };
    let wb = state.metrics().store_write_backs.clone();
    let r = call(state, fleet, "write_back", fleet.store.write_back(id, snap)).await;
    match &r {
        Ok(WriteBack::Done(v)) => {
            st.version = *v;
            st.unsynced = false;
            st.uncertain_commit = None;
            st.answered_here = true;
            fleet.pending().remove(id);
            wb.with_label_values(&["ok"]).inc();
            tracing::info!(session = %id, "session written back to the store");
        }
        Ok(WriteBack::Conflict) => {
            wb.with_label_values(&["conflict"]).inc();
            st.version = 0;
            st.unsynced = false;
            st.uncertain_commit = None;
            st.answered_here = false;
            fleet.pending().remove(id);
            tracing::warn!(session = %id, "frames answered here while the store was unreachable are dropped: another replica changed or deleted the session meanwhile");
        }
        Ok(WriteBack::Busy) => {}
        Err(_) => {
            wb.with_label_values(&["failed"]).inc();
        }
    }
    r
}

/// Writes back every session answered here while the store was unreachable
/// (skipping those busy with a frame: that frame writes them back itself).
async fn flush(state: &AppState, fleet: &Fleet) {
    let pending: HashSet<String> = fleet.pending().iter().cloned().collect();
    if pending.is_empty() {
        return;
    }
    let token = new_id();
    for s in state.sessions().all() {
        if !pending.contains(&s.id) {
            continue;
        }
        let Ok(mut st) = s.state.try_lock() else {
            continue;
        };
        if st.unsynced
            && write_back(state, fleet, &s.id, &mut st, &token)
                .await
                .is_err()
        {
            return;
        }
    }
    // Sessions no longer held here have nothing left to write.
    let held: HashSet<String> = state
        .sessions()
        .all()
        .into_iter()
        .map(|s| s.id.clone())
        .collect();
    fleet.pending().retain(|id| held.contains(id));
    state
        .metrics()
        .store_degraded
        .set(i64::from(fleet.degraded().is_some()));
}

/// At shutdown: one last try, bounded, to write back what was answered
/// while the store was unreachable.
pub(crate) async fn final_flush(state: &AppState) {
    let Some(fleet) = state.fleet() else {
        return;
    };
    if fleet.pending().is_empty() {
        return;
    }
    let done = tokio::time::timeout(Duration::from_secs(2), flush(state, fleet)).await;
    let left = fleet.pending().len();
    if done.is_err() || left > 0 {
        tracing::warn!(
            sessions = left,
            "stopping with sessions answered while the store was unreachable not written back"
        );
    }
}

/// The fleet's housekeeping, run every [`PROBE_EVERY`] until shutdown:
/// probes the store (often while it is unreachable, now and then while it
/// is idle), writes back what was answered meanwhile, and keeps sessions in
/// use here alive in the store (every quarter TTL).
pub(crate) async fn maintain(state: AppState) {
    let Some(fleet) = state.fleet() else {
        return;
    };
    let mut stop = state.shutdown_signal();
    let mut tick = tokio::time::interval(PROBE_EVERY);
    let touch_every = state.config().session_ttl / 4;
    let (mut touched, mut probed) = (Instant::now(), Instant::now() - IDLE_PROBE_EVERY);
    loop {
        tokio::select! {
            _ = tick.tick() => {}
            _ = stop.wait_for(|s| *s) => break,
        }
        let pending = !fleet.pending().is_empty();
        if fleet.is_unreachable() || pending || probed.elapsed() >= IDLE_PROBE_EVERY {
            probed = Instant::now();
            if call(&state, fleet, "ping", fleet.store.ping())
                .await
                .is_err()
            {
                continue;
            }
            flush(&state, fleet).await;
        }
        if touched.elapsed() >= touch_every {
            touched = Instant::now();
            let ids = state.sessions().active_ids();
            if !ids.is_empty() {
                let _ = call(&state, fleet, "touch", fleet.store.touch(&ids)).await;
            }
        }
    }
}
