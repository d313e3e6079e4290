//! HTTP handlers of SPEC §4. Each reads and checks its input, hands the model
//! work to the engine and shapes the reply; every failure is an [`ApiError`].

use std::sync::Arc;
use std::time::Instant;

use axum::body::Bytes;
use axum::extract::multipart::{Multipart, MultipartRejection};
use axum::extract::rejection::BytesRejection;
use axum::extract::ws::rejection::WebSocketUpgradeRejection;
use axum::extract::ws::WebSocketUpgrade;
use axum::extract::{Path, State};
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use image::RgbImage;
use serde_json::json;

use super::error::{parse_json, ApiError};
use super::{overlay, AppState};
use crate::engine::{TrackJob, TrackResult, VqaJob};
use crate::model::preprocess::decode_image;
use crate::model::Noise;
use crate::protocol::{
    CreateSessionReply, CreateSessionRequest, TimingMs, TrackReply, VqaReply, VqaRequest,
};
use crate::session::Session;

use crate::elapsed_ms as ms;

/// `GET /healthz`: liveness plus what is loaded; 503 "unhealthy" once an
/// engine worker thread has died.
pub async fn healthz(State(state): State<AppState>) -> (StatusCode, Json<serde_json::Value>) {
    let m = state.engine().info();
    let (code, status) = match state.engine().healthy() {
        true => (StatusCode::OK, "ok"),
        false => (StatusCode::SERVICE_UNAVAILABLE, "unhealthy"),
    };
    (
        code,
        Json(json!({
            "status": status,
            "can_track": m.can_track,
            "history_frames": m.history_frames,
            "sessions": state.sessions().len(),
            "queue_depth": state.engine().queue_depth(),
            "uptime_s": state.uptime().as_secs(),
        })),
    )
}

/// `GET /metrics`: Prometheus text format.
pub async fn metrics(State(state): State<AppState>) -> Result<Response, ApiError> {
    let m = state.metrics();
    m.queue_depth.set(state.engine().queue_depth() as i64);
    m.jobs_running.set(state.engine().running() as i64);
    m.sessions.set(state.sessions().len() as i64);
    let text = m.render().map_err(ApiError::internal)?;
    Ok((
        [(
            header::CONTENT_TYPE,
            "text/plain; version=0.0.4; charset=utf-8",
        )],
        text,
    )
        .into_response())
}

pub async fn not_found() -> ApiError {
    ApiError::new(
        StatusCode::NOT_FOUND,
        "not_found",
        "no such route; see docs/SERVER.md",
    )
}

pub async fn method_not_allowed() -> ApiError {
    ApiError::new(
        StatusCode::METHOD_NOT_ALLOWED,
        "method_not_allowed",
        "this route does not take that method; see docs/SERVER.md",
    )
}

pub(crate) use crate::engine::TextKind;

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

/// `POST /v1/sessions` {"instruction", "seed"?, "zero_noise"?} → 201 {"session_id"}.
pub async fn create_session(
    State(state): State<AppState>,
    body: Result<Bytes, BytesRejection>,
) -> Result<Response, ApiError> {
    let req: CreateSessionRequest = parse_json(&body?)?;
    check_text(&state, req.instruction.clone(), TextKind::Instruction).await?;
    let noise = if req.zero_noise {
        Noise::Zero
    } else {
        Noise::Seed(req.seed.unwrap_or(0))
    };
    let s = state.sessions().create(req.instruction, noise)?;
    tracing::info!(session = %s.id, "session created");
    Ok((
        StatusCode::CREATED,
        Json(CreateSessionReply {
            session_id: s.id.clone(),
        }),
    )
        .into_response())
}

/// `DELETE /v1/sessions/{id}` → 204.
pub async fn delete_session(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<StatusCode, ApiError> {
    if state.sessions().remove(&id) {
        tracing::info!(session = %id, "session deleted");
        Ok(StatusCode::NO_CONTENT)
    } else {
        Err(ApiError::session_not_found(&id))
    }
}

fn session(state: &AppState, id: &str) -> Result<Arc<Session>, ApiError> {
    state
        .sessions()
        .get(id)
        .ok_or_else(|| ApiError::session_not_found(id))
}

/// Decodes frames on the blocking pool (never on a tokio worker).
async fn decode_frames(
    state: &AppState,
    frames: Vec<Bytes>,
) -> Result<(Vec<RgbImage>, f64), ApiError> {
    let limits = state.config().image_limits;
    let t = Instant::now();
    let images = tokio::task::spawn_blocking(move || {
        frames
            .iter()
            .enumerate()
            .map(|(i, b)| {
                decode_image(b, limits).map_err(|e| {
                    let mut err = ApiError::from(e);
                    if frames.len() > 1 {
                        err.message = format!("frame {i}: {}", err.message);
                    }
                    err
                })
            })
            .collect::<Result<Vec<_>, ApiError>>()
    })
    .await
    .map_err(|e| ApiError::internal(e.to_string()))??;
    Ok((images, ms(t)))
}

/// The reply to a tracking step, with every stage timed into the metrics.
fn track_reply(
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
/// whole step answers a session's frames one at a time, in arrival order.
/// On any error the session is left as it was (the frame does not count).
pub(crate) async fn session_frame(
    state: &AppState,
    session: &Arc<Session>,
    frame: Bytes,
    dropped_frames: Option<u64>,
) -> Result<TrackReply, ApiError> {
    let _active = session.activate();
    let mut st = session.state.lock().await;
    if session.is_removed() {
        return Err(ApiError::session_not_found(&session.id));
    }
    let start = Instant::now();
    let (images, decode_ms) = decode_frames(state, vec![frame.clone()]).await?;
    let job = TrackJob {
        history: st.history.iter().cloned().collect(),
        images,
        instruction: st.instruction.clone(),
        noise: st.noise.clone(),
    };
    let res = state.engine().track(job).await?;
    let tokens = res
        .new_frames
        .first()
        .cloned()
        .ok_or_else(|| ApiError::internal("the engine returned no frame tokens"))?;
    st.push_frame(tokens, state.engine().info().history_frames);
    let index = st.next_index;
    st.next_index += 1;
    st.last_frame = Some((frame, res.output.best.clone()));
    drop(st);
    Ok(track_reply(
        state,
        Some(session.id.clone()),
        index,
        &res,
        decode_ms,
        start,
        dropped_frames,
    ))
}

/// `POST /v1/sessions/{id}/frames`, body = one JPEG or PNG → [`TrackReply`].
pub async fn post_frame(
    State(state): State<AppState>,
    Path(id): Path<String>,
    body: Result<Bytes, BytesRejection>,
) -> Result<Json<TrackReply>, ApiError> {
    let body = body?;
    let s = session(&state, &id)?;
    Ok(Json(session_frame(&state, &s, body, None).await?))
}

/// `POST /v1/sessions/{id}/vqa` {"question"} → {"answer"} over the session's
/// frames (its history window, oldest first).
pub async fn session_vqa(
    State(state): State<AppState>,
    Path(id): Path<String>,
    body: Result<Bytes, BytesRejection>,
) -> Result<Json<VqaReply>, ApiError> {
    let req: VqaRequest = parse_json(&body?)?;
    let s = session(&state, &id)?;
    check_text(&state, req.question.clone(), TextKind::Question).await?;
    let _active = s.activate();
    let history = s.state.lock().await.history.iter().cloned().collect();
    let start = Instant::now();
    let out = state
        .engine()
        .vqa(VqaJob {
            history,
            images: Vec::new(),
            question: req.question,
        })
        .await?;
    state.metrics().observe_ms("llm", out.llm_ms);
    state.metrics().observe_ms("total", ms(start));
    Ok(Json(VqaReply { answer: out.answer }))
}

/// `GET /v1/sessions/{id}/frames/latest.png`: the last answered frame with
/// its waypoints drawn in (see [`overlay`]).
pub async fn latest_frame_png(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    let s = session(&state, &id)?;
    let last = s.state.lock().await.last_frame.clone();
    let Some((frame, waypoints)) = last else {
        return Err(ApiError::new(
            StatusCode::NOT_FOUND,
            "no_frame",
            format!(
                "session `{id}` has no answered frame yet; POST one to /v1/sessions/{id}/frames"
            ),
        ));
    };
    let camera_height = state.engine().info().camera_height;
    let limits = state.config().image_limits;
    let png = tokio::task::spawn_blocking(move || -> Result<Vec<u8>, ApiError> {
        let mut img = decode_image(&frame, limits)?;
        overlay::draw_waypoints(&mut img, &waypoints, camera_height);
        let mut out = std::io::Cursor::new(Vec::new());
        img.write_to(&mut out, image::ImageFormat::Png)
            .map_err(|e| ApiError::internal(format!("cannot encode PNG: {e}")))?;
        Ok(out.into_inner())
    })
    .await
    .map_err(|e| ApiError::internal(e.to_string()))??;
    Ok(([(header::CONTENT_TYPE, "image/png")], png).into_response())
}

/// `GET /v1/sessions/{id}/stream`: upgrades to the WebSocket of [`super::ws`].
pub async fn stream(
    State(state): State<AppState>,
    Path(id): Path<String>,
    ws: Result<WebSocketUpgrade, WebSocketUpgradeRejection>,
) -> Result<Response, ApiError> {
    let s = session(&state, &id)?;
    let ws = ws.map_err(|r| {
        ApiError::new(
            r.status(),
            "not_websocket",
            format!("{}; open this route as a WebSocket", r.body_text()),
        )
    })?;
    let max = state.config().max_body_bytes;
    Ok(ws
        .max_message_size(max)
        .max_frame_size(max)
        .on_upgrade(move |socket| super::ws::serve_socket(state, s, socket)))
}

/// The fields of a stateless multipart request.
struct Upload {
    text: Option<String>,
    frames: Vec<Bytes>,
    seed: Option<u64>,
    zero_noise: bool,
}

/// Reads `text_field` (instruction or question), `frame` files and, for
/// tracking, `seed` / `zero_noise`. Unknown fields are refused so a typo
/// (`frames`) is not silently ignored.
async fn read_upload(
    state: &AppState,
    mp: Result<Multipart, MultipartRejection>,
    text_field: &'static str,
    noise_fields: bool,
) -> Result<Upload, ApiError> {
    let mut mp = mp?;
    let mut up = Upload {
        text: None,
        frames: Vec::new(),
        seed: None,
        zero_noise: false,
    };
    let max = state.config().max_request_frames;
    while let Some(field) = mp.next_field().await? {
        let name = field.name().unwrap_or("").to_string();
        match name.as_str() {
            "frame" => {
                if up.frames.len() == max {
                    return Err(ApiError::bad_request(
                        "too_many_frames",
                        format!(
                            "at most {max} frames per request; use a session for longer videos"
                        ),
                    ));
                }
                up.frames.push(field.bytes().await?);
            }
            n if n == text_field => up.text = Some(field.text().await?),
            "seed" if noise_fields => {
                let t = field.text().await?;
                up.seed = Some(t.trim().parse().map_err(|_| {
                    ApiError::new(
                        StatusCode::UNPROCESSABLE_ENTITY,
                        "invalid_field",
                        format!("seed `{t}` is not an unsigned integer"),
                    )
                })?);
            }
            "zero_noise" if noise_fields => {
                let t = field.text().await?;
                up.zero_noise = matches!(t.trim(), "true" | "1");
            }
            other => {
                return Err(ApiError::new(
                    StatusCode::UNPROCESSABLE_ENTITY,
                    "invalid_field",
                    format!(
                        "unknown multipart field `{other}`; expected `{text_field}` and `frame`"
                    ),
                ))
            }
        }
    }
    if up.text.is_none() {
        return Err(ApiError::new(
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid_field",
            format!("missing multipart field `{text_field}`"),
        ));
    }
    if up.frames.is_empty() {
        return Err(ApiError::new(
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid_field",
            "missing multipart field `frame` (one or more JPEG/PNG files, oldest first)",
        ));
    }
    Ok(up)
}

/// `POST /v1/track` multipart (`instruction`, `frame`…, oldest first; the
/// last is the current frame; optional `seed`, `zero_noise`) → [`TrackReply`]
/// with `frame_index` = number of frames − 1, as `trackvla track` prints.
pub async fn track_multipart(
    State(state): State<AppState>,
    mp: Result<Multipart, MultipartRejection>,
) -> Result<Json<TrackReply>, ApiError> {
    let up = read_upload(&state, mp, "instruction", true).await?;
    let instruction = up.text.unwrap_or_default();
    check_text(&state, instruction.clone(), TextKind::Instruction).await?;
    let n = up.frames.len() as u64;
    let start = Instant::now();
    // Only the current frame and the last `history_frames` before it reach the
    // model; older ones are not decoded or encoded.
    let keep = state.engine().info().history_frames + 1;
    let mut frames = up.frames;
    let drop = frames.len().saturating_sub(keep);
    frames.drain(..drop);
    let (images, decode_ms) = decode_frames(&state, frames).await?;
    let noise = if up.zero_noise {
        Noise::Zero
    } else {
        Noise::Seed(up.seed.unwrap_or(0))
    };
    let res = state
        .engine()
        .track(TrackJob {
            history: Vec::new(),
            images,
            instruction,
            noise,
        })
        .await?;
    Ok(Json(track_reply(
        &state,
        None,
        n - 1,
        &res,
        decode_ms,
        start,
        None,
    )))
}

/// `POST /v1/vqa` multipart (`question`, `frame`…, oldest first) → {"answer"}.
pub async fn vqa_multipart(
    State(state): State<AppState>,
    mp: Result<Multipart, MultipartRejection>,
) -> Result<Json<VqaReply>, ApiError> {
    let up = read_upload(&state, mp, "question", false).await?;
    let question = up.text.unwrap_or_default();
    check_text(&state, question.clone(), TextKind::Question).await?;
    let start = Instant::now();
    let (images, decode_ms) = decode_frames(&state, up.frames).await?;
    let out = state
        .engine()
        .vqa(VqaJob {
            history: Vec::new(),
            images,
            question,
        })
        .await?;
    let m = state.metrics();
    m.observe_ms("decode", decode_ms);
    m.observe_ms("vision", out.vision_ms);
    m.observe_ms("llm", out.llm_ms);
    m.observe_ms("total", ms(start));
    Ok(Json(VqaReply { answer: out.answer }))
}
