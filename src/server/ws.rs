//! `GET /v1/sessions/{id}/stream`: one WebSocket per robot camera.
//!
//! Client → server: a binary message is one JPEG/PNG frame; a text message
//! `{"instruction": "…"}` changes the instruction from the next processed
//! frame on (no reply). Server → client: one text message per processed
//! frame, the same JSON as `POST …/frames` plus `dropped_frames`, or an error
//! `{"error":{"code","message"}}`; an error does not close the stream, except
//! `session_not_found` (the session was deleted or expired). The stream is
//! also closed when it goes quiet or leaves its error replies unread (below).
//!
//! Newest frame wins: a reader keeps only the latest unprocessed frame; when
//! a newer one arrives first, the older is dropped and counted, and the next
//! reply says how many were dropped since the previous reply. So a slow model
//! always answers the freshest view instead of falling behind.
//!
//! A stream that went quiet is closed: the server pings every
//! `ws_ping_interval`, and a client that sends nothing (not even a pong) for
//! `ws_idle_timeout` is closed (1000, "idle"), so its session can expire. A
//! client that does not read its replies is closed too: at most
//! `ws_max_pending_errors` error replies wait (one more closes with 1008), and
//! a reply that cannot be sent within the idle timeout ends the stream.
//!
//! The logic is generic over `Sink`/`Stream` of axum messages so it can be
//! driven without a network; [`serve_socket`] binds it to a real socket.

use std::collections::VecDeque;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use axum::body::Bytes;
use axum::extract::ws::{close_code, CloseFrame, Message, WebSocket};
use futures_util::{Sink, SinkExt, Stream, StreamExt};
use tokio::sync::Notify;

use super::error::{parse_json, ApiError};
use super::frames::{check_text, session_frame, TextKind};
use super::AppState;
use crate::protocol::StreamControl;
use crate::session::Session;

/// Why a stream ended; decides the close frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
enum End {
    /// The client closed or the connection failed.
    #[default]
    Client,
    /// No message from the client for the idle timeout.
    Idle,
    /// Too many error replies left unread.
    Overflow,
    /// The session was deleted or expired.
    SessionGone,
    /// The server is shutting down.
    Shutdown,
}

impl End {
    fn close_frame(self) -> Option<CloseFrame> {
        let (code, reason) = match self {
            End::Client => return None,
            End::Idle => (close_code::NORMAL, "idle"),
            End::Overflow => (close_code::POLICY, "too many unread error replies"),
            End::SessionGone => (close_code::NORMAL, "session gone"),
            End::Shutdown => (close_code::AWAY, "server shutting down"),
        };
        Some(CloseFrame {
            code,
            reason: reason.into(),
        })
    }
}

/// What the reader has left for the processor.
#[derive(Default)]
struct Pending {
    /// The newest unprocessed frame.
    frame: Option<Bytes>,
    /// Frames replaced before being processed, since the last reply.
    dropped: u64,
    instruction: Option<String>,
    /// Errors about client messages, to send in order (bounded).
    errors: VecDeque<ApiError>,
    /// Set once the reader has stopped, with why.
    ended: Option<End>,
}

struct Mailbox {
    pending: Mutex<Pending>,
    notify: Notify,
}

impl Mailbox {
    fn update(&self, f: impl FnOnce(&mut Pending)) {
        f(&mut self.pending.lock().unwrap_or_else(|e| e.into_inner()));
        self.notify.notify_one();
    }
    fn take(&self) -> Pending {
        let mut p = self.pending.lock().unwrap_or_else(|e| e.into_inner());
        let ended = p.ended;
        let mut taken = std::mem::take(&mut *p);
        // The end is a state, not a message: later takes still see it.
        p.ended = ended;
        taken.ended = ended;
        taken
    }
}

/// Splits a real socket and runs [`drive`] on it.
pub async fn serve_socket(state: AppState, session: Arc<Session>, socket: WebSocket) {
    let (sink, stream) = socket.split();
    drive(state, session, sink, stream).await;
}

/// Runs one stream until the client closes or goes quiet, the session goes
/// away, or the server shuts down (then the frame in flight is finished and
/// answered).
pub async fn drive<S, R, E>(state: AppState, session: Arc<Session>, mut sink: S, mut stream: R)
where
    S: Sink<Message> + Unpin + Send,
    R: Stream<Item = Result<Message, E>> + Unpin + Send,
{
    let _active = session.activate();
    let _stream_guard = state.stream_opened();
    tracing::info!(session = %session.id, "stream opened");
    let cfg = state.config();
    let (idle, ping_every, max_errors) = (
        cfg.ws_idle_timeout,
        cfg.ws_ping_interval,
        cfg.ws_max_pending_errors,
    );
    let mailbox = Mailbox {
        pending: Mutex::new(Pending::default()),
        notify: Notify::new(),
    };
    let mut stop_read = state.shutdown_signal();
    let reader = async {
        let end = loop {
            let msg = tokio::select! {
                m = tokio::time::timeout(idle, stream.next()) => match m {
                    Ok(m) => m,
                    Err(_) => break End::Idle,
                },
                _ = stop_read.wait_for(|s| *s) => break End::Shutdown,
            };
            match msg {
                Some(Ok(Message::Binary(b))) => mailbox.update(|p| {
                    if p.frame.replace(b).is_some() {
                        p.dropped += 1;
                    }
                }),
                Some(Ok(Message::Text(t))) => {
                    let control = parse_json::<StreamControl>(t.as_str().as_bytes());
                    let mut overflow = false;
                    mailbox.update(|p| match control {
                        Ok(c) => p.instruction = Some(c.instruction),
                        Err(e) if p.errors.len() < max_errors => p.errors.push_back(e),
                        Err(_) => overflow = true,
                    });
                    if overflow {
                        break End::Overflow;
                    }
                }
                Some(Ok(Message::Close(_))) | Some(Err(_)) | None => break End::Client,
                Some(Ok(_)) => {} // ping/pong: answered by the socket; they count as activity
            }
        };
        mailbox.update(|p| p.ended = Some(end));
    };
    let processor = async {
        let mut ping =
            tokio::time::interval_at(tokio::time::Instant::now() + ping_every, ping_every);
        loop {
            let notified = mailbox.notify.notified();
            let p = mailbox.take();
            if p.ended == Some(End::Overflow) {
                return End::Overflow;
            }
            for e in p.errors {
                state.metrics().refused(e.code);
                if send_json(&mut sink, &e.body(), idle).await.is_err() {
                    return End::Client;
                }
            }
            if let Some(instruction) = p.instruction {
                let changed =
                    match check_text(&state, instruction.clone(), TextKind::Instruction).await {
                        Ok(()) => super::sync::set_instruction(&state, &session, instruction).await,
                        Err(e) => Err(e),
                    };
                match changed {
                    Ok(()) => {}
                    Err(e) => {
                        state.metrics().refused(e.code);
                        if send_json(&mut sink, &e.body(), idle).await.is_err() {
                            return End::Client;
                        }
                    }
                }
            }
            if let Some(frame) = p.frame {
                state.metrics().dropped_frames.inc_by(p.dropped);
                // Keep pinging while the frame is processed, so a client that
                // waits for a slow answer is not taken for a silent one.
                let step = session_frame(&state, &session, frame, Some(p.dropped), None);
                tokio::pin!(step);
                let result = loop {
                    tokio::select! {
                        r = &mut step => break r,
                        _ = ping.tick() => {
                            if !ping_sent(&mut sink, idle).await {
                                return End::Client;
                            }
                        }
                    }
                };
                let sent = match result {
                    Ok(reply) => send_json(&mut sink, &reply, idle).await,
                    Err(e) => {
                        state.metrics().refused(e.code);
                        let gone = e.code == "session_not_found";
                        // An error answers a frame too: it carries the frames dropped
                        // before it, so clients can keep their in-flight bookkeeping.
                        let mut body = e.body();
                        body.dropped_frames = Some(p.dropped);
                        let r = send_json(&mut sink, &body, idle).await;
                        if gone {
                            return End::SessionGone;
                        }
                        r
                    }
                };
                if sent.is_err() {
                    return End::Client;
                }
                continue;
            }
            if let Some(end) = p.ended {
                return end;
            }
            tokio::select! {
                _ = notified => {}
                _ = ping.tick() => {
                    if !ping_sent(&mut sink, idle).await {
                        return End::Client;
                    }
                }
            }
        }
    };
    // The reader ends first on close, idle or shutdown, and the processor then
    // answers what is pending; if the processor ends first (session gone, a
    // client that does not read), reading stops.
    let end = {
        tokio::pin!(reader, processor);
        tokio::select! {
            end = &mut processor => end,
            _ = &mut reader => processor.await,
        }
    };
    if end != End::Client {
        let close = sink.send(Message::Close(end.close_frame()));
        let _ = tokio::time::timeout(Duration::from_secs(1), close).await;
    }
    tracing::info!(session = %session.id, reason = ?end, "stream closed");
}

/// Sends a ping; false if it could not be sent within `limit`.
async fn ping_sent<S: Sink<Message> + Unpin>(sink: &mut S, limit: Duration) -> bool {
    matches!(
        tokio::time::timeout(limit, sink.send(Message::Ping(Bytes::new()))).await,
        Ok(Ok(()))
    )
}

/// Sends one JSON text message, giving up after `limit` (a client that does
/// not read its replies).
async fn send_json<S, T>(sink: &mut S, value: &T, limit: Duration) -> Result<(), ()>
where
    S: Sink<Message> + Unpin,
    T: serde::Serialize,
{
    let text = serde_json::to_string(value).map_err(|_| ())?;
    match tokio::time::timeout(limit, sink.send(Message::Text(text.into()))).await {
        Ok(Ok(())) => Ok(()),
        _ => Err(()),
    }
}
