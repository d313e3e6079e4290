//! Request guards, applied in this order on `/v1` routes: the browser origin,
//! the API key (failed attempts rate-limited per client), the declared body
//! size. On every route: a request timeout, and counting by route, status and
//! refusal code. See [`super::app`] for where each sits.

use std::any::Any;
use std::time::Instant;

use axum::extract::{MatchedPath, Request, State};
use axum::http::{header, HeaderValue, StatusCode};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};

use super::conn::peer_ip;
use super::error::{ApiError, ErrorCode};
use super::AppState;

/// Constant-time comparison, so the key cannot be guessed byte by byte.
fn same_key(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// The token of `Authorization: Bearer TOKEN` (the scheme is case-insensitive).
fn bearer(value: &str) -> Option<&str> {
    let (scheme, token) = value.trim_start().split_once(' ')?;
    scheme
        .eq_ignore_ascii_case("bearer")
        .then(|| token.trim())
        .filter(|t| !t.is_empty())
}

/// 429 `rate_limited` for `what` with the time until a token is back.
pub(super) fn too_many(what: &str, wait: std::time::Duration) -> ApiError {
    let secs = wait.as_secs_f64().ceil().max(1.0) as u64;
    ApiError::new(
        StatusCode::TOO_MANY_REQUESTS,
        "rate_limited",
        format!("too many {what} from this address; retry in {secs} s"),
    )
    .with_retry_after(secs)
}

/// `Authorization: Bearer KEY` on every `/v1` route when a key is set. An
/// address that failed `auth_failure_rate` times is refused (429) until its
/// bucket refills, even with the right key, so the key cannot be guessed fast.
pub(super) async fn require_key(
    State(state): State<AppState>,
    req: Request,
    next: Next,
) -> Result<Response, ApiError> {
    let Some(key) = &state.config().api_key else {
        return Ok(next.run(req).await);
    };
    let ip = peer_ip(&req, &state.config().trusted_proxies);
    if let Some(wait) = state.auth_failures().exhausted(ip) {
        return Err(too_many("failed authentications", wait));
    }
    let given = req
        .headers()
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(bearer);
    let refusal = match given {
        Some(g) if same_key(g.as_bytes(), key.as_bytes()) => return Ok(next.run(req).await),
        Some(_) => "wrong API key",
        None => "missing API key; send `Authorization: Bearer KEY`",
    };
    let _ = state.auth_failures().take(ip);
    Err(ApiError::new(
        StatusCode::UNAUTHORIZED,
        "unauthorized",
        refusal,
    ))
}

/// A request whose `Origin` is not allowed is refused (403): a web page in a
/// lab member's browser cannot drive the server, whatever its content type.
pub(super) async fn check_origin(
    State(state): State<AppState>,
    req: Request,
    next: Next,
) -> Result<Response, ApiError> {
    if let Some(origin) = req.headers().get(header::ORIGIN) {
        let origin = origin.to_str().unwrap_or("");
        let allowed = &state.config().allowed_origins;
        if !allowed.iter().any(|a| a == "*" || a == origin) {
            return Err(ApiError::new(
                StatusCode::FORBIDDEN,
                "origin_not_allowed",
                format!("origin `{origin}` is not allowed; add it with --allowed-origin"),
            ));
        }
    }
    Ok(next.run(req).await)
}

/// Refuses a body whose `Content-Length` is over the limit before reading
/// it (413), so a client learns at once and no bandwidth is wasted. Bodies
/// without a length are cut off at the limit by `DefaultBodyLimit` (also 413).
pub(super) async fn refuse_oversized(
    State(state): State<AppState>,
    req: Request,
    next: Next,
) -> Result<Response, ApiError> {
    let max = state.config().max_body_bytes;
    let len = req
        .headers()
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse::<u64>().ok());
    if let Some(len) = len.filter(|&l| l > max as u64) {
        return Err(ApiError::new(
            StatusCode::PAYLOAD_TOO_LARGE,
            "body_too_large",
            format!("the body has {len} bytes, more than the limit of {max}; send smaller frames (JPEG) or raise --max-body-bytes"),
        ));
    }
    Ok(next.run(req).await)
}

/// Bounds a whole request (body read, waiting for the model, the model's
/// work): past `--request-timeout-secs` it is answered 408 and its work is
/// dropped (a queued job whose client is gone is skipped by the engine).
pub(super) async fn request_timeout(
    State(state): State<AppState>,
    req: Request,
    next: Next,
) -> Response {
    let limit = state.config().request_timeout;
    match tokio::time::timeout(limit, next.run(req)).await {
        Ok(resp) => resp,
        Err(_) => {
            let mut resp = ApiError::new(
                StatusCode::REQUEST_TIMEOUT,
                "request_timeout",
                format!(
                    "the request took longer than {} s; send bodies promptly or raise --request-timeout-secs",
                    limit.as_secs_f64()
                ),
            )
            .into_response();
            resp.headers_mut()
                .insert(header::CONNECTION, HeaderValue::from_static("close"));
            resp
        }
    }
}

/// Counts every routed request by route template and status, and every
/// refusal by its error code; times each request.
pub(super) async fn count_request(
    State(state): State<AppState>,
    req: Request,
    next: Next,
) -> Response {
    let route = req
        .extensions()
        .get::<MatchedPath>()
        .map(|p| p.as_str().to_owned())
        .unwrap_or_else(|| "unmatched".into());
    let t = Instant::now();
    let resp = next.run(req).await;
    let m = state.metrics();
    m.requests
        .with_label_values(&[route.as_str(), resp.status().as_str()])
        .inc();
    m.request_seconds
        .with_label_values(&[route.as_str()])
        .observe(t.elapsed().as_secs_f64());
    if let Some(ErrorCode(code)) = resp.extensions().get::<ErrorCode>() {
        m.refused(code);
    }
    resp
}

/// The header naming the replica that answered (`--replica-id`).
pub const REPLICA_HEADER: &str = "x-trackvla-replica";

/// Names this replica on every response, so operators and tests behind a
/// balancer can see who answered.
pub(super) async fn name_replica(
    State(state): State<AppState>,
    req: Request,
    next: Next,
) -> Response {
    let mut resp = next.run(req).await;
    let id = &state.config().replica_id;
    if !id.is_empty() {
        if let Ok(v) = HeaderValue::from_str(id) {
            resp.headers_mut().insert(REPLICA_HEADER, v);
        }
    }
    resp
}

/// A handler that panicked: 500 `internal`, logged; the connection and the
/// server carry on.
pub(super) fn panic_reply(err: Box<dyn Any + Send + 'static>) -> Response {
    let msg = crate::engine::panic_message(err.as_ref());
    ApiError::internal(format!("the request handler failed: {msg}")).into_response()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bearer_scheme_is_case_insensitive() {
        assert_eq!(bearer("Bearer k"), Some("k"));
        assert_eq!(bearer("bearer k"), Some("k"));
        assert_eq!(bearer("BEARER  k "), Some("k"));
        assert_eq!(bearer("Basic k"), None);
        assert_eq!(bearer("Bearer "), None);
        assert_eq!(bearer("Bearerk"), None);
    }
}
