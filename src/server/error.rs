//! [`ApiError`]: every failure of a route, as `{"error":{"code","message"}}`
//! with its status. Faults are split: input problems are 4xx with a message
//! saying what to fix; internal ones are logged and answered 500.

use axum::extract::multipart::{MultipartError, MultipartRejection};
use axum::extract::rejection::BytesRejection;
use axum::http::{header, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;

use crate::engine::EngineError;
use crate::protocol::{ErrorDetail, ErrorReply};
use crate::session::SessionError;
use crate::Error;

/// The code of an error reply, kept in the response's extensions so the
/// request counter can count refusals by code.
#[derive(Debug, Clone, Copy)]
pub struct ErrorCode(pub &'static str);

/// An error reply: status, stable code, message, optional `Retry-After`.
#[derive(Debug, Clone)]
pub struct ApiError {
    pub status: StatusCode,
    pub code: &'static str,
    pub message: String,
    pub retry_after_s: Option<u64>,
}

impl ApiError {
    pub fn new(status: StatusCode, code: &'static str, message: impl Into<String>) -> Self {
        Self {
            status,
            code,
            message: message.into(),
            retry_after_s: None,
        }
    }
    pub fn bad_request(code: &'static str, message: impl Into<String>) -> Self {
        Self::new(StatusCode::BAD_REQUEST, code, message)
    }
    pub fn session_not_found(id: &str) -> Self {
        Self::new(
            StatusCode::NOT_FOUND,
            "session_not_found",
            format!("session `{id}` is unknown or expired; create one with POST /v1/sessions"),
        )
    }
    pub fn internal(message: impl Into<String>) -> Self {
        Self::new(StatusCode::INTERNAL_SERVER_ERROR, "internal", message)
    }
    pub fn shutting_down() -> Self {
        Self::new(
            StatusCode::SERVICE_UNAVAILABLE,
            "shutting_down",
            "the server is shutting down",
        )
    }
    /// Adds `Retry-After: secs`.
    pub fn with_retry_after(mut self, secs: u64) -> Self {
        self.retry_after_s = Some(secs);
        self
    }
    /// The JSON body, also sent as a WebSocket text message.
    pub fn body(&self) -> ErrorReply {
        ErrorReply {
            error: ErrorDetail {
                code: self.code.to_string(),
                message: self.message.clone(),
            },
            dropped_frames: None,
        }
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        if self.status.is_server_error() && self.status != StatusCode::SERVICE_UNAVAILABLE {
            tracing::error!(code = self.code, message = %self.message, "request failed");
        }
        let mut resp = (self.status, Json(self.body())).into_response();
        resp.extensions_mut().insert(ErrorCode(self.code));
        if let Some(s) = self.retry_after_s {
            if let Ok(v) = HeaderValue::from_str(&s.to_string()) {
                resp.headers_mut().insert(header::RETRY_AFTER, v);
            }
        }
        if self.status == StatusCode::UNAUTHORIZED {
            resp.headers_mut()
                .insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer"));
        }
        resp
    }
}

impl From<Error> for ApiError {
    fn from(e: Error) -> Self {
        let msg = e.to_string();
        match e {
            Error::Image(_) => {
                Self::bad_request("bad_image", format!("{msg}; send one JPEG or PNG"))
            }
            Error::ImageSize { .. } => Self::bad_request("bad_image_size", msg),
            Error::ImagePixels { .. } => Self::bad_request("image_too_many_pixels", msg),
            Error::ImageAspect { .. } => Self::bad_request("image_aspect", msg),
            Error::PromptTooLong { .. } => Self::bad_request(
                "prompt_too_long",
                format!("{msg}; shorten the instruction or question"),
            ),
            Error::TextTooLong { .. } => Self::bad_request("text_too_long", msg),
            Error::Invalid(_) | Error::SpecialToken { .. } => {
                Self::bad_request("invalid_input", msg)
            }
            Error::DeadlineExceeded { .. } => {
                Self::new(StatusCode::SERVICE_UNAVAILABLE, "deadline_exceeded", msg)
                    .with_retry_after(1)
            }
            Error::NoActionHead => Self::new(StatusCode::NOT_IMPLEMENTED, "cannot_track", msg),
            Error::DeviceOutOfMemory(_) => Self::new(
                StatusCode::SERVICE_UNAVAILABLE,
                "device_out_of_memory",
                format!("{msg}; retry shortly (fewer sessions at once need less)"),
            )
            .with_retry_after(1),
            _ => Self::internal(msg),
        }
    }
}

impl From<EngineError> for ApiError {
    fn from(e: EngineError) -> Self {
        match e {
            EngineError::Busy { .. } => {
                Self::new(StatusCode::SERVICE_UNAVAILABLE, "queue_full", e.to_string())
                    .with_retry_after(1)
            }
            EngineError::Closed => Self::new(
                StatusCode::SERVICE_UNAVAILABLE,
                "shutting_down",
                e.to_string(),
            ),
            EngineError::DeadlineExceeded { .. } => Self::new(
                StatusCode::SERVICE_UNAVAILABLE,
                "deadline_exceeded",
                e.to_string(),
            )
            .with_retry_after(1),
            EngineError::Model(m) => m.into(),
            EngineError::Panicked(_) => Self::internal(e.to_string()),
        }
    }
}

impl From<SessionError> for ApiError {
    fn from(e: SessionError) -> Self {
        match e {
            SessionError::Full { retry_after_s, .. } => Self::new(
                StatusCode::SERVICE_UNAVAILABLE,
                "session_limit",
                e.to_string(),
            )
            .with_retry_after(retry_after_s),
            SessionError::Busy { .. } => Self::new(
                StatusCode::SERVICE_UNAVAILABLE,
                "session_busy",
                e.to_string(),
            )
            .with_retry_after(1),
        }
    }
}

/// Body read failures: over the size limit (413) or a broken stream (400).
impl From<BytesRejection> for ApiError {
    fn from(r: BytesRejection) -> Self {
        body_error(r.status(), r.body_text())
    }
}

impl From<MultipartRejection> for ApiError {
    fn from(r: MultipartRejection) -> Self {
        match r.status() {
            StatusCode::PAYLOAD_TOO_LARGE => body_error(r.status(), r.body_text()),
            _ => Self::bad_request(
                "bad_multipart",
                format!("{}; send multipart/form-data", r.body_text()),
            ),
        }
    }
}

/// A part that cannot be read is the client's fault (a broken or stalled
/// stream, a malformed part): 400, never the 500 axum gives a failed read.
impl From<MultipartError> for ApiError {
    fn from(r: MultipartError) -> Self {
        let status = match r.status() {
            StatusCode::PAYLOAD_TOO_LARGE => StatusCode::PAYLOAD_TOO_LARGE,
            _ => StatusCode::BAD_REQUEST,
        };
        body_error(status, r.body_text())
    }
}

fn body_error(status: StatusCode, text: String) -> ApiError {
    if status == StatusCode::PAYLOAD_TOO_LARGE {
        ApiError::new(
            status,
            "body_too_large",
            format!("{text}; the request body limit is set by --max-body-bytes"),
        )
    } else {
        ApiError::new(status, "bad_body", text)
    }
}

/// A JSON request body: the `Content-Type` must be `application/json` (415
/// otherwise, so a cross-origin `text/plain` form post cannot pass as JSON),
/// then [`parse_json`].
pub fn json_body<T: serde::de::DeserializeOwned>(
    headers: &axum::http::HeaderMap,
    bytes: &[u8],
) -> Result<T, ApiError> {
    let ct = headers
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .unwrap_or("");
    let essence = ct.split(';').next().unwrap_or("").trim();
    if !essence.eq_ignore_ascii_case("application/json") {
        let given = if ct.is_empty() { "none" } else { ct };
        return Err(ApiError::new(
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            "unsupported_media_type",
            format!("the body must be JSON with `Content-Type: application/json` (given: {given}); with curl use --json or -H 'Content-Type: application/json'"),
        ));
    }
    parse_json(bytes)
}

/// JSON text: syntax errors → 400 `bad_json`; a missing or mistyped field
/// → 422 `invalid_field`.
pub fn parse_json<T: serde::de::DeserializeOwned>(bytes: &[u8]) -> Result<T, ApiError> {
    serde_json::from_slice(bytes).map_err(|e| match e.classify() {
        serde_json::error::Category::Data => ApiError::new(
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid_field",
            format!("JSON body does not match: {e}"),
        ),
        _ => ApiError::bad_request("bad_json", format!("body is not valid JSON: {e}")),
    })
}
