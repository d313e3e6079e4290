//! The frame pipeline that HTTP routes and WebSocket streams share: text
//! checks, bounded decoding, one session step, and the tracking reply.
//!
//! Cheap refusals come first: a full model queue is answered before a frame
//! is decoded, and decoding runs on the blocking pool behind a gate of
//! `--max-decodes` permits, so a burst of large frames cannot take every core
//! or every byte of memory at once.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Instant;

use axum::body::Bytes;
use image::RgbImage;

use super::error::ApiError;
use super::{sync, AppState};
use crate::elapsed_ms as ms;
pub(crate) use crate::engine::TextKind;
use crate::engine::{TrackJob, TrackResult};
use crate::model::preprocess::{decode_image, resize_center_crop};
use crate::protocol::{TimingMs, TrackReply};
use crate::session::Session;

/// Validates an instruction or question before any frame is processed (see
/// [`crate::engine::Engine::check_text`]: byte cap, not empty, no special
/// tokens, fits the context). A hopeless text is refused when the session is
/// made or the request arrives, not after the vision tower has run.
pub(crate) async fn check_text(
    state: &AppState,
    text: String,
    kind: TextKind,
) -> Result<(), ApiError> {
    let engine = state.engine().clone();
    tokio::task::spawn_blocking(move || engine.check_text(kind, &text))
        .await
        .map_err(|e| ApiError::internal(e.to_string()))??;
    Ok(())
}

/// Decodes frames on the blocking pool (never on a tokio worker), at most
/// `--max-decodes` requests at once; a request waits for its turn (bounded by
/// the request timeout). Each frame is cut to the vision tower's centre crop
/// as soon as it is decoded (SPEC §1.1; the tower's own preprocessing leaves a
/// crop unchanged), so a request holds one full-size frame at a time and the
/// model worker receives only crops. The permit stays with the decoding task;
/// if the client goes away, the task stops at the next frame.
pub(crate) async fn decode_frames(
    state: &AppState,
    frames: Vec<Bytes>,
) -> Result<(Vec<RgbImage>, f64), ApiError> {
    let limits = state.config().image_limits;
    let size = state.engine().info().image_size;
    let t = Instant::now();
    let permit = state.decode_permit().await?;
    let cancel = CancelOnDrop::default();
    let cancelled = cancel.0.clone();
    let images = tokio::task::spawn_blocking(move || {
        let _permit = permit;
        let n = frames.len();
        let mut out = Vec::with_capacity(n);
        for (i, b) in frames.iter().enumerate() {
            if cancelled.load(Ordering::Relaxed) {
                return Err(ApiError::internal("the request was abandoned"));
            }
            let img = decode_image(b, limits).map_err(|e| {
                let mut err = ApiError::from(e);
                if n > 1 {
                    err.message = format!("frame {i}: {}", err.message);
                }
                err
            })?;
            out.push(resize_center_crop(&img, size));
        }
        Ok(out)
    })
    .await
    .map_err(|e| ApiError::internal(e.to_string()))??;
    drop(cancel);
    Ok((images, ms(t)))
}

/// Raises its flag when dropped: a blocking task watching it stops early
/// once the request that started it is gone.
#[derive(Default)]
pub(crate) struct CancelOnDrop(pub(crate) Arc<AtomicBool>);

impl Drop for CancelOnDrop {
    fn drop(&mut self) {
        self.0.store(true, Ordering::Relaxed);
    }
}

/// The reply to a tracking step, with every stage timed into the metrics.
pub(crate) fn track_reply(
    state: &AppState,
    session_id: Option<String>,
    frame_index: u64,
    res: &TrackResult,
    decode_ms: f64,
    start: Instant,
    dropped_frames: Option<u64>,
) -> TrackReply {
    let out = &res.output;
    let timing = TimingMs {
        decode: decode_ms,
        vision: res.vision_ms,
        llm: out.times.llm_ms,
        action: out.times.action_ms,
        total: ms(start),
    };
    let m = state.metrics();
    m.observe_ms("decode", timing.decode);
    m.observe_ms("vision", timing.vision);
    m.observe_ms("llm", timing.llm);
    m.observe_ms("action", timing.action);
    m.observe_ms("total", timing.total);
    let dt = state.engine().info().waypoint_dt;
    TrackReply {
        session_id,
        frame_index,
        waypoints: out.best.clone(),
        dt,
        score: out.best_score,
        anchor: out.best_index,
        timing_ms: timing,
        dropped_frames,
    }
}

/// One frame of a session: decode, encode once, track with the session's
/// history window, then slide the window. Holding the session's lock for the
/// whole step answers a session's frames one at a time, in arrival order;
/// with a shared store the session's lease does the same across replicas
/// ([`super::sync`]). On any error the session is left as it was (the frame
/// does not count). A frame whose `key` (`Idempotency-Key`) is the last
/// answered frame's gets that reply again.
pub(crate) async fn session_frame(
    state: &AppState,
    session: &Arc<Session>,
    frame: Bytes,
    dropped_frames: Option<u64>,
    key: Option<String>,
) -> Result<TrackReply, ApiError> {
    let _active = session.activate();
    // Cheap refusals before waiting for the session or decoding anything.
    let _queued = session.try_enqueue()?;
    state.check_queue_room()?;
    let mut st = session.state.lock().await;
    if session.is_removed() {
        return Err(ApiError::session_not_found(&session.id));
    }
    let step = sync::begin_frame(state, session, &mut st, key.as_deref()).await?;
    if let sync::Step::Replay(reply) = &step {
        return serde_json::from_str(reply)
            .map_err(|e| ApiError::internal(format!("a stored reply is unreadable: {e}")));
    }
    // Frees the session's lease in the store if this frame ends (or its
    // client goes away) before the commit does.
    let mut lease = sync::LeaseGuard::new(state, &session.id, &step);
    let start = Instant::now();
    let work = async {
        let (images, decode_ms) = decode_frames(state, vec![frame.clone()]).await?;
        let job = TrackJob {
            history: st.history.iter().cloned().collect(),
            images,
            instruction: st.instruction.clone(),
            noise: st.noise.clone(),
        };
        let res = state
            .engine()
            .track(job)
            .await
            .map_err(|e| state.engine_error(e))?;
        Ok((res, decode_ms))
    };
    let ((res, decode_ms), confirmed) = sync::holding(state, &session.id, &step, work).await?;
    state.record_job_ms(res.model_ms());
    let tokens = res
        .new_frames
        .first()
        .cloned()
        .ok_or_else(|| ApiError::internal("the engine returned no frame tokens"))?;
    let index = st.next_index;
    let reply = track_reply(
        state,
        Some(session.id.clone()),
        index,
        &res,
        decode_ms,
        start,
        dropped_frames,
    );
    let stored = match &key {
        Some(k) => Some((
            k.clone(),
            serde_json::to_string(&reply).map_err(|e| ApiError::internal(e.to_string()))?,
        )),
        None => None,
    };
    let answered = sync::Answered {
        tokens: &tokens,
        reply: stored.as_ref().map(|(k, r)| (k.as_str(), r.as_str())),
        confirmed,
    };
    sync::commit_frame(state, session, &mut st, &step, &mut lease, answered).await?;
    st.push_frame(tokens, state.engine().info().history_frames);
    st.next_index += 1;
    st.last_frame = Some((frame, res.output.best.clone()));
    st.last_reply = stored;
    drop(st);
    Ok(reply)
}
