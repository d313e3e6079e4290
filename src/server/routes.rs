//! HTTP handlers of SPEC §4. Each reads and checks its input, hands the model
//! work to the engine and shapes the reply; every failure is an [`ApiError`].

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Instant;

use axum::body::Bytes;
use axum::extract::multipart::{Multipart, MultipartRejection};
use axum::extract::rejection::BytesRejection;
use axum::extract::ws::rejection::WebSocketUpgradeRejection;
use axum::extract::ws::WebSocketUpgrade;
use axum::extract::{ConnectInfo, Path, State};
use axum::http::{header, HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::{Extension, Json};
use serde_json::json;

use super::error::{json_body, ApiError};
use super::frames::{check_text, decode_frames, session_frame, track_reply, TextKind};
use super::{overlay, AppState};
use crate::engine::{TrackJob, VqaJob};
use crate::model::preprocess::decode_image;
use crate::model::Noise;
use crate::protocol::{CreateSessionReply, CreateSessionRequest, TrackReply, VqaReply, VqaRequest};
use crate::session::Session;

use crate::elapsed_ms as ms;

/// `GET /healthz`: liveness plus what is loaded; 503 "unhealthy" once an
/// engine worker thread has died; "degraded" (still 200: it serves what it
/// can) while the shared session store is unreachable, with the reason.
pub async fn healthz(State(state): State<AppState>) -> (StatusCode, Json<serde_json::Value>) {
    let m = state.engine().info();
    let degraded = state.degraded();
    let (code, status) = match (state.engine().healthy(), &degraded) {
        (false, _) => (StatusCode::SERVICE_UNAVAILABLE, "unhealthy"),
        (true, Some(_)) => (StatusCode::OK, "degraded"),
        (true, None) => (StatusCode::OK, "ok"),
    };
    let store = match state.config().store {
        Some(_) => "redis",
        None => "memory",
    };
    (
        code,
        Json(json!({
            "status": status,
            "reason": degraded,
            "session_store": store,
            "replica": state.config().replica_id,
            "can_track": m.can_track,
            "history_frames": m.history_frames,
            "device": m.device,
            "dtype": m.dtype,
            "cpu_kernel": m.cpu_kernel,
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
    let skipped = state.engine().skipped();
    m.set_jobs_skipped(skipped.abandoned, skipped.deadline);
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

/// `POST /v1/sessions` {"instruction", "seed"?, "zero_noise"?} → 201
/// {"session_id"}; at most `--session-rate-per-min` per client address.
pub async fn create_session(
    State(state): State<AppState>,
    peer: Option<Extension<ConnectInfo<SocketAddr>>>,
    headers: HeaderMap,
    body: Result<Bytes, BytesRejection>,
) -> Result<Response, ApiError> {
    let req: CreateSessionRequest = json_body(&headers, &body?)?;
    let ip = super::conn::client_ip(
        peer.map(|Extension(c)| c),
        &headers,
        &state.config().trusted_proxies,
    );
    if let Err(wait) = state.session_rate().take(ip) {
        return Err(super::middleware::too_many("sessions created", wait));
    }
    check_text(&state, req.instruction.clone(), TextKind::Instruction).await?;
    let noise = if req.zero_noise {
        Noise::Zero
    } else {
        Noise::Seed(req.seed.unwrap_or(0))
    };
    let s = super::sync::create(&state, req.instruction, noise).await?;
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
    if super::sync::delete(&state, &id).await? {
        tracing::info!(session = %id, "session deleted");
        Ok(StatusCode::NO_CONTENT)
    } else {
        Err(ApiError::session_not_found(&id))
    }
}

/// The session `id`, here or (with a shared store) loaded from the store.
async fn session(state: &AppState, id: &str) -> Result<Arc<Session>, ApiError> {
    super::sync::find(state, id).await
}

/// `POST /v1/sessions/{id}/frames`, body = one JPEG or PNG → [`TrackReply`].
/// With `Idempotency-Key: K`, a frame retried with the key of the session's
/// last answered frame gets that frame's reply again and is not counted twice.
pub async fn post_frame(
    State(state): State<AppState>,
    Path(id): Path<String>,
    headers: HeaderMap,
    body: Result<Bytes, BytesRejection>,
) -> Result<Json<TrackReply>, ApiError> {
    let body = body?;
    let key = idempotency_key(&headers)?;
    let s = session(&state, &id).await?;
    Ok(Json(session_frame(&state, &s, body, None, key).await?))
}

/// Longest accepted `Idempotency-Key`.
const MAX_IDEMPOTENCY_KEY: usize = 128;

/// The `Idempotency-Key` header: visible ASCII, at most 128 bytes.
fn idempotency_key(headers: &HeaderMap) -> Result<Option<String>, ApiError> {
    let Some(v) = headers.get("idempotency-key") else {
        return Ok(None);
    };
    let bad = || {
        ApiError::bad_request(
            "invalid_input",
            format!("Idempotency-Key must be 1–{MAX_IDEMPOTENCY_KEY} visible ASCII characters"),
        )
    };
    let k = v.to_str().map_err(|_| bad())?.trim();
    if k.is_empty() || k.len() > MAX_IDEMPOTENCY_KEY || !k.bytes().all(|b| b.is_ascii_graphic()) {
        return Err(bad());
    }
    Ok(Some(k.to_string()))
}

/// `POST /v1/sessions/{id}/vqa` {"question"} → {"answer"} over the session's
/// frames (its history window, oldest first).
pub async fn session_vqa(
    State(state): State<AppState>,
    Path(id): Path<String>,
    headers: HeaderMap,
    body: Result<Bytes, BytesRejection>,
) -> Result<Json<VqaReply>, ApiError> {
    let req: VqaRequest = json_body(&headers, &body?)?;
    let s = session(&state, &id).await?;
    check_text(&state, req.question.clone(), TextKind::Question).await?;
    let _active = s.activate();
    let history = {
        let mut st = s.state.lock().await;
        super::sync::refresh(&state, &s, &mut st).await?;
        st.history.iter().cloned().collect()
    };
    state.check_queue_room()?;
    let start = Instant::now();
    let out = state
        .engine()
        .vqa(VqaJob {
            history,
            images: Vec::new(),
            question: req.question,
        })
        .await
        .map_err(|e| state.engine_error(e))?;
    state.record_job_ms(out.vision_ms + out.llm_ms);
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
    let s = session(&state, &id).await?;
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
    // Decoding and encoding a full frame: behind the same gate as frames.
    let permit = state.decode_permit().await?;
    let png = tokio::task::spawn_blocking(move || -> Result<Vec<u8>, ApiError> {
        let _permit = permit;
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
    slot: Option<Extension<super::conn::Slot>>,
    ws: Result<WebSocketUpgrade, WebSocketUpgradeRejection>,
) -> Result<Response, ApiError> {
    let s = session(&state, &id).await?;
    let ws = ws.map_err(|r| {
        ApiError::new(
            r.status(),
            "not_websocket",
            format!("{}; open this route as a WebSocket", r.body_text()),
        )
    })?;
    let max = state.config().max_body_bytes;
    // The stream keeps the connection's slot under `--max-connections`.
    let slot = slot.map(|Extension(slot)| slot);
    Ok(ws
        .max_message_size(max)
        .max_frame_size(max)
        .on_upgrade(move |socket| async move {
            super::ws::serve_socket(state, s, socket).await;
            drop(slot);
        }))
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
    state.check_queue_room()?;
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
        .await
        .map_err(|e| state.engine_error(e))?;
    state.record_job_ms(res.model_ms());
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
    state.check_queue_room()?;
    let start = Instant::now();
    let (images, decode_ms) = decode_frames(&state, up.frames).await?;
    let out = state
        .engine()
        .vqa(VqaJob {
            history: Vec::new(),
            images,
            question,
        })
        .await
        .map_err(|e| state.engine_error(e))?;
    state.record_job_ms(out.vision_ms + out.llm_ms);
    let m = state.metrics();
    m.observe_ms("decode", decode_ms);
    m.observe_ms("vision", out.vision_ms);
    m.observe_ms("llm", out.llm_ms);
    m.observe_ms("total", ms(start));
    Ok(Json(VqaReply { answer: out.answer }))
}
