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
//! whose last frame it answered itself (its copy is then known fresh),
//! issuing their frame indices locally; their state is written back when the
//! store answers again (checked every [`PROBE_EVERY`]). Every other session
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
use crate::store::{self, Begin, Commit, Created, NewFrame, Snapshot, Store, StoreError};

/// How often an unreachable store is probed (and pending write-backs tried).
pub const PROBE_EVERY: Duration = Duration::from_millis(250);
/// `Retry-After` of a request refused because the store is unreachable.
const STORE_RETRY_S: u64 = 1;

/// This replica's link to the shared store, with what it knows of its health.
pub(crate) struct Fleet {
    store: Store,
    /// Set when a call fails to reach the store; cleared by the next success.
    unreachable: AtomicBool,
    reason: StdMutex<String>,
    /// Sessions answered while the store was unreachable, to write back.
    pending: StdMutex<HashSet<String>>,
}

impl Fleet {
    pub(crate) fn new(store: Store) -> Self {
        Self {
            store,
            unreachable: AtomicBool::new(false),
            reason: StdMutex::new(String::new()),
            pending: StdMutex::new(HashSet::new()),
        }
    }
    fn pending(&self) -> std::sync::MutexGuard<'_, HashSet<String>> {
        self.pending.lock().unwrap_or_else(|e| e.into_inner())
    }
    /// Why the replica is degraded, if it is: the store unreachable, or
    /// sessions answered meanwhile not yet written back.
    pub(crate) fn degraded(&self) -> Option<String> {
        if self.unreachable.load(Ordering::SeqCst) {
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
                *fleet.reason.lock().unwrap_or_else(|e| e.into_inner()) = e.to_string();
                fleet.unreachable.store(true, Ordering::SeqCst);
            }
            tracing::warn!(op, error = %e, "session store call failed");
        }
    }
    m.store_degraded.set(i64::from(fleet.degraded().is_some()));
    r
}

fn unavailable(e: &StoreError) -> ApiError {
    ApiError::new(
        StatusCode::SERVICE_UNAVAILABLE,
        "store_unavailable",
        format!("{e}; this replica cannot answer this session now, retry shortly"),
    )
    .with_retry_after(STORE_RETRY_S)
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
    let st = SessionState::new(instruction, noise);
    let made = call(
        state,
        fleet,
        "create",
        fleet
            .store
            .create(&id, &st.instruction, &st.noise, st.created_ms),
    )
    .await
    .map_err(|e| unavailable(&e))?;
    match made {
        Created::Yes => {
            // Not `answered_here`: only a frame answered here makes this copy
            // the one to trust while the store is unreachable.
            let mut st = st;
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

/// Session `id`: this replica's copy, else loaded from the store; 404 when
/// unknown or expired, 503 when the store cannot say.
pub(crate) async fn find(state: &AppState, id: &str) -> Result<Arc<Session>, ApiError> {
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
        Err(e) => Err(unavailable(&e)),
    }
}

/// Deletes session `id` everywhere; false if it was unknown or expired.
pub(crate) async fn delete(state: &AppState, id: &str) -> Result<bool, ApiError> {
    let here = state.sessions().remove(id);
    let Some(fleet) = state.fleet() else {
        return Ok(here);
    };
    fleet.pending().remove(id);
    let stored = call(state, fleet, "delete", fleet.store.delete(id))
        .await
        .map_err(|e| unavailable(&e))?;
    Ok(stored || here)
}

/// How a frame of a session goes ahead ([`begin_frame`]).
pub(crate) enum Step {
    /// No store: this process's copy is the session.
    Local,
    /// The store's lease is held with this token; the copy is current.
    Leased(String),
    /// The store is unreachable and this replica's copy is known fresh.
    Offline,
    /// The frame with this idempotency key was answered before: its reply.
    Replay(String),
}

/// Gets `st` ready for a frame of `session`: with a store, takes the
/// session's lease (waiting while another replica answers one of its
/// frames, up to the job timeout) and reloads the copy if the store moved.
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
    let offline = |st: &SessionState, e: &StoreError| {
        if st.answered_here {
            Ok(local_replay(st).unwrap_or(Step::Offline))
        } else {
            Err(unavailable(e))
        }
    };
    if fleet.unreachable.load(Ordering::SeqCst) && st.answered_here {
        // Known down: do not make the robot wait for a timeout per frame.
        return Ok(local_replay(st).unwrap_or(Step::Offline));
    }
    let token = new_id();
    let give_up = Instant::now() + state.config().engine.job_timeout;
    loop {
        let began = call(
            state,
            fleet,
            "begin",
            fleet.store.begin(id, &token, key, store::now_ms()),
        )
        .await;
        match began {
            Err(e) => return offline(st, &e),
            Ok(Begin::Gone) => {
                state.sessions().remove(id);
                return Err(ApiError::session_not_found(id));
            }
            Ok(Begin::Replay(reply)) => return Ok(Step::Replay(reply)),
            Ok(Begin::Busy { wait }) => {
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
            }
            Ok(Begin::Ready { version }) => {
                let cache = state.metrics().session_cache.clone();
                if version == st.version && !st.unsynced {
                    cache.with_label_values(&["hit"]).inc();
                    return Ok(Step::Leased(token));
                }
                if version == st.version && st.unsynced {
                    // Frames answered here while the store was down: store
                    // them before this one.
                    cache.with_label_values(&["hit"]).inc();
                    write_back(state, fleet, id, st).await.map_err(|e| {
                        release(state, id, &token);
                        unavailable(&e)
                    })?;
                    return Ok(Step::Leased(token));
                }
                cache.with_label_values(&["miss"]).inc();
                if st.unsynced {
                    state
                        .metrics()
                        .store_write_backs
                        .with_label_values(&["conflict"])
                        .inc();
                    fleet.pending().remove(id);
                    tracing::warn!(session = %id, "frames answered here while the store was unreachable are dropped: another replica answered the session meanwhile");
                }
                match reload(state, fleet, id, st).await {
                    Ok(true) => return Ok(Step::Leased(token)),
                    Ok(false) => {
                        state.sessions().remove(id);
                        return Err(ApiError::session_not_found(id));
                    }
                    Err(e) => {
                        release(state, id, &token);
                        return Err(unavailable(&e));
                    }
                }
            }
        }
    }
}

/// Frees a lease in the background (a frame that failed before its commit;
/// if the store is unreachable the lease simply expires).
fn release(state: &AppState, id: &str, token: &str) {
    let (state, id, token) = (state.clone(), id.to_string(), token.to_string());
    tokio::spawn(async move {
        if let Some(fleet) = state.fleet() {
            let _ = call(&state, fleet, "release", fleet.store.release(&id, &token)).await;
        }
    });
}

/// Runs `work` (a frame's model step) while renewing the step's lease, and
/// frees the lease if the work fails.
pub(crate) async fn holding<T>(
    state: &AppState,
    id: &str,
    step: &Step,
    work: impl Future<Output = Result<T, ApiError>>,
) -> Result<T, ApiError> {
    let (Some(fleet), Step::Leased(token)) = (state.fleet(), step) else {
        return work.await;
    };
    let every = fleet.store.config().lease / 3;
    let mut tick = tokio::time::interval_at(tokio::time::Instant::now() + every, every);
    tokio::pin!(work);
    let r = loop {
        tokio::select! {
            r = &mut work => break r,
            _ = tick.tick() => {
                // A lost lease shows at the commit; nothing to do here.
                let _ = call(state, fleet, "renew", fleet.store.renew(id, token)).await;
            }
        }
    };
    if r.is_err() {
        release(state, id, token);
    }
    r
}

/// Records a frame answered under `step`: with a store, commits its tokens
/// (and reply) under the lease; if the store has become unreachable, keeps
/// it here to write back. Call before applying the frame to `st`; on an
/// error the frame must not count.
pub(crate) async fn commit_frame(
    state: &AppState,
    session: &Session,
    st: &mut SessionState,
    step: &Step,
    tokens: &HistoryFrame,
    reply: Option<(&str, &str)>,
) -> Result<(), ApiError> {
    let Some(fleet) = state.fleet() else {
        return Ok(());
    };
    let id = session.id.as_str();
    let token = match step {
        Step::Local | Step::Replay(_) => return Ok(()),
        Step::Offline => {
            keep_for_write_back(fleet, id, st);
            return Ok(());
        }
        Step::Leased(t) => t,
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
            st.version = if clean { version } else { 0 };
            st.answered_here = clean;
            Ok(())
        }
        Ok(Commit::Lost) => {
            st.version = 0;
            st.answered_here = false;
            Err(ApiError::new(
                StatusCode::SERVICE_UNAVAILABLE,
                "session_conflict",
                format!("session `{id}`: the frame outlasted its lease and another replica may have answered one since; it was not counted, send it again"),
            )
            .with_retry_after(1))
        }
        Ok(Commit::Gone) => {
            state.sessions().remove(id);
            Err(ApiError::session_not_found(id))
        }
        // The lease was ours and nothing else writes under it: the copy is
        // fresh, so the frame counts here and is written back later.
        Err(_) => {
            keep_for_write_back(fleet, id, st);
            Ok(())
        }
    }
}

fn keep_for_write_back(fleet: &Fleet, id: &str, st: &mut SessionState) {
    st.unsynced = true;
    st.answered_here = true;
    fleet.pending().insert(id.to_string());
}

/// Brings `st` up to the stored session before a read (a VQA over its
/// history); served from the copy when the store is unreachable and the copy
/// is known fresh.
pub(crate) async fn refresh(
    state: &AppState,
    session: &Session,
    st: &mut SessionState,
) -> Result<(), ApiError> {
    let Some(fleet) = state.fleet() else {
        return Ok(());
    };
    let id = session.id.as_str();
    if st.unsynced || (fleet.unreachable.load(Ordering::SeqCst) && st.answered_here) {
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
                Err(e) => Err(unavailable(&e)),
            }
        }
        Ok(None) => {
            state.sessions().remove(id);
            Err(ApiError::session_not_found(id))
        }
        Err(e) if st.answered_here => {
            let _ = e;
            Ok(())
        }
        Err(e) => Err(unavailable(&e)),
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
            st.version = if v == st.version + 1 { v } else { 0 };
            st.instruction = instruction;
            Ok(())
        }
        Ok(None) => {
            state.sessions().remove(id);
            Err(ApiError::session_not_found(id))
        }
        Err(_) if st.answered_here => {
            st.instruction = instruction;
            keep_for_write_back(fleet, id, &mut st);
            Ok(())
        }
        Err(e) => Err(unavailable(&e)),
    }
}

/// Writes `st` back (it holds what the store has not seen).
async fn write_back(
    state: &AppState,
    fleet: &Fleet,
    id: &str,
    st: &mut SessionState,
) -> Result<(), StoreError> {
    let snap = Snapshot {
        seen_version: st.version,
        instruction: &st.instruction,
        noise: &st.noise,
        created_ms: st.created_ms,
        next_index: st.next_index,
        last_reply: st.last_reply.as_ref(),
        history: st.history.iter().collect(),
    };
    let wb = state.metrics().store_write_backs.clone();
    match call(state, fleet, "write_back", fleet.store.write_back(id, snap)).await {
        Ok(Some(v)) => {
            st.version = v;
            st.unsynced = false;
            st.answered_here = true;
            fleet.pending().remove(id);
            wb.with_label_values(&["ok"]).inc();
            tracing::info!(session = %id, "session written back to the store");
            Ok(())
        }
        Ok(None) => {
            wb.with_label_values(&["conflict"]).inc();
            st.version = 0;
            st.unsynced = false;
            st.answered_here = false;
            fleet.pending().remove(id);
            tracing::warn!(session = %id, "frames answered here while the store was unreachable are dropped: another replica answered the session meanwhile");
            Ok(())
        }
        Err(e) => {
            wb.with_label_values(&["failed"]).inc();
            Err(e)
        }
    }
}

/// The fleet's housekeeping, run every [`PROBE_EVERY`] until shutdown:
/// probes an unreachable store, writes back what was answered meanwhile, and
/// keeps sessions in use here alive in the store (every quarter TTL).
pub(crate) async fn maintain(state: AppState) {
    let Some(fleet) = state.fleet() else {
        return;
    };
    let mut stop = state.shutdown_signal();
    let mut tick = tokio::time::interval(PROBE_EVERY);
    let touch_every = state.config().session_ttl / 4;
    let mut touched = Instant::now();
    loop {
        tokio::select! {
            _ = tick.tick() => {}
            _ = stop.wait_for(|s| *s) => break,
        }
        let pending: Vec<String> = fleet.pending().iter().cloned().collect();
        if fleet.unreachable.load(Ordering::SeqCst) || !pending.is_empty() {
            if call(&state, fleet, "ping", fleet.store.ping())
                .await
                .is_err()
            {
                continue;
            }
            for s in state.sessions().all() {
                if !pending.contains(&s.id) {
                    continue;
                }
                let mut st = s.state.lock().await;
                if st.unsynced && write_back(&state, fleet, &s.id, &mut st).await.is_err() {
                    break;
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
        if touched.elapsed() >= touch_every {
            touched = Instant::now();
            let ids = state.sessions().active_ids();
            if !ids.is_empty() {
                let _ = call(&state, fleet, "touch", fleet.store.touch(&ids)).await;
            }
        }
    }
}
