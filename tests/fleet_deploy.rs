//! The shipped `deploy/nginx.conf` in front of real `trackvla serve`
//! replicas (tests/harness/fleet.rs): the config passes `nginx -t` and
//! mirrors the server's limits; a session's requests always reach the same
//! replica; WebSocket streams, HTTPS, the body limit and the per-robot
//! creation limit work through it; a killed replica's share moves to the
//! others; and a POST that reached a replica is never sent to a second one.
//!
//! With single-process sessions a session lives on the replica that made
//! it, so these tests make sessions directly on a replica and observe the
//! proxy's routing from the answers (`no_frame` from the replica that holds
//! the session, `session_not_found` from any other) and from the access log,
//! which names the replica that answered each request.

use std::time::{Duration, Instant};

use futures_util::{SinkExt, StreamExt};
use reqwest::StatusCode;
use serde_json::{json, Value};
use tokio_tungstenite::tungstenite::Message;

use trackvla::protocol::TrackReply;
use trackvla::server::ServerConfig;

mod harness;
use harness::fleet::*;
use harness::*;

/// `n` replicas with the default flags, started together.
async fn replicas(n: usize) -> Vec<Child> {
    spawn_replicas(n, &[], &[]).await
}

/// `n` requests of `/healthz` through the proxy, each answered 200.
async fn healthz_ok(http: &reqwest::Client, nginx: &Nginx, n: usize) {
    for _ in 0..n {
        let r = http
            .get(format!("{}/healthz", nginx.http_base()))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), StatusCode::OK);
    }
}

/// Creates a session at `base` (a replica or the proxy); returns its id.
async fn create(http: &reqwest::Client, base: &str) -> String {
    let r = http
        .post(format!("{base}/v1/sessions"))
        .json(&json!({ "instruction": INSTRUCTION }))
        .send()
        .await
        .unwrap();
    let status = r.status();
    let text = r.text().await.unwrap();
    assert_eq!(status, StatusCode::CREATED, "{text}");
    let v: Value = serde_json::from_str(&text).unwrap();
    v["session_id"].as_str().unwrap().to_string()
}

/// The error code of `GET /v1/sessions/{id}/frames/latest.png` through the
/// proxy for a session without frames: `no_frame` where the replica that
/// answers holds the session, `session_not_found` where it does not.
async fn probe(http: &reqwest::Client, nginx: &Nginx, id: &str) -> String {
    let url = format!("{}/v1/sessions/{id}/frames/latest.png", nginx.http_base());
    let r = http.get(url).send().await.unwrap();
    assert_eq!(r.status(), StatusCode::NOT_FOUND);
    let v: Value = r.json().await.unwrap();
    v["error"]["code"].as_str().unwrap().to_string()
}

/// A session made on `replica` whose id the proxy routes to that replica
/// (sessions are made there until one hashes to it), and the ids of the
/// sessions made on the way, which the proxy routes elsewhere.
async fn session_routed_to(
    http: &reqwest::Client,
    nginx: &Nginx,
    replica: &Child,
) -> (String, Vec<String>) {
    let base = format!("http://{}", replica.addr);
    let mut elsewhere = Vec::new();
    for _ in 0..40 {
        let id = create(http, &base).await;
        match probe(http, nginx, &id).await.as_str() {
            "no_frame" => return (id, elsewhere),
            "session_not_found" => elsewhere.push(id),
            other => panic!("unexpected answer {other}"),
        }
    }
    panic!("no session of 40 made on {} is routed to it", replica.addr);
}

/// The upstream of every access-log line for session `id`.
fn upstreams_of(log: &[Value], id: &str) -> Vec<String> {
    log.iter()
        .filter(|l| l["session"] == id)
        .map(|l| l["upstream"].as_str().unwrap().to_string())
        .collect()
}

/// Every value of the simple directive `directive` in `conf`, in file order
/// (comments and blocks such as `server {` ignored).
fn directive_values(conf: &str, directive: &str) -> Vec<String> {
    conf.lines()
        .map(|l| l.split('#').next().unwrap().trim())
        .filter(|l| l.ends_with(';'))
        .filter_map(|l| l.strip_prefix(directive)?.strip_prefix(' '))
        .map(|v| v.trim().trim_end_matches(';').trim().to_string())
        .collect()
}

fn secs(v: &str) -> u64 {
    v.strip_suffix('s')
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("not a time in seconds: {v}"))
}

#[test]
fn shipped_config_passes_nginx_t() {
    let replicas = ["127.0.0.1:1".to_string(), "127.0.0.1:2".to_string()];
    let check = nginx_check(&replicas);
    assert!(
        check.ok,
        "nginx -t refused the shipped config:\n{}",
        check.output
    );
    assert!(
        check.output.contains("test is successful"),
        "{}",
        check.output
    );

    // The substitution replaced the example replicas, ports and paths.
    let shipped = std::fs::read_to_string(shipped_nginx_conf()).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let rendered = render_nginx_conf(
        &shipped,
        &NginxSite {
            replicas: &replicas,
            http_port: 1080,
            https_port: 1443,
            cert: &dir.path().join("c.pem"),
            key: &dir.path().join("k.pem"),
            dir: dir.path(),
        },
    );
    let servers = directive_values(&rendered, "server");
    assert_eq!(
        servers,
        [
            "127.0.0.1:1 max_fails=2 fail_timeout=10s",
            "127.0.0.1:2 max_fails=2 fail_timeout=10s"
        ]
    );
    assert_eq!(
        directive_values(&rendered, "listen"),
        ["127.0.0.1:1080", "127.0.0.1:1443 ssl"]
    );
    // Nothing is left pointing at the system's folders.
    for line in rendered
        .lines()
        .filter(|l| !l.trim_start().starts_with('#'))
    {
        assert!(
            !line.contains("/var/") && !line.contains("/etc/"),
            "a system path is left in the rendered config: {line}"
        );
    }
}

/// The proxy's limits and timeouts are the server's defaults
/// (docs/SERVER.md, "Limits and timeouts"), so a robot gets the same answer
/// through the proxy as from a replica.
#[test]
fn shipped_config_matches_the_server_limits() {
    let conf = std::fs::read_to_string(shipped_nginx_conf()).unwrap();
    let d = ServerConfig::default();
    let one = |name: &str| {
        let v = directive_values(&conf, name);
        assert_eq!(v.len(), 1, "{name}: {v:?}");
        v[0].clone()
    };
    let mib: usize = one("client_max_body_size")
        .strip_suffix('m')
        .unwrap()
        .parse()
        .unwrap();
    assert_eq!(mib * 1024 * 1024, d.max_body_bytes);
    assert_eq!(
        secs(&one("client_header_timeout")),
        d.header_timeout.as_secs()
    );
    assert_eq!(secs(&one("client_body_timeout")), d.body_timeout.as_secs());
    // Upstream keep-alive below the replica's idle close; robots' keep-alive
    // as the replica's.
    let keepalive = directive_values(&conf, "keepalive_timeout");
    assert_eq!(keepalive.len(), 2, "{keepalive:?}");
    assert!(secs(&keepalive[0]) < d.header_timeout.as_secs());
    assert_eq!(secs(&keepalive[1]), d.header_timeout.as_secs());
    // Requests: above the replica's request timeout (its 408 comes first);
    // streams: above the idle timeout and the ping interval.
    let read = directive_values(&conf, "proxy_read_timeout");
    assert_eq!(read.len(), 2, "{read:?}");
    assert!(secs(&read[0]) > d.request_timeout.as_secs());
    assert!(secs(&read[1]) > d.ws_idle_timeout.as_secs());
    assert!(secs(&read[1]) > d.ws_ping_interval.as_secs());
    // Session creations per address, as the replicas would count them.
    let zone = one("limit_req_zone");
    assert!(
        zone.ends_with(&format!("rate={}r/m", d.session_rate.per_minute)),
        "{zone}"
    );
    // nginx lets burst + 1 through at once.
    let limit = one("limit_req");
    assert!(
        limit.contains(&format!("burst={} ", d.session_rate.burst - 1)),
        "{limit}"
    );
    // Retries never resend a request a replica has taken.
    assert_eq!(one("proxy_next_upstream"), "error timeout");
    assert_eq!(one("hash"), "$trackvla_session consistent");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_session_always_reaches_the_same_replica() {
    let fleet = replicas(2).await;
    let nginx = Nginx::start(&addrs(&fleet));
    let http = reqwest::Client::new();

    let mut routed = Vec::new();
    let mut elsewhere = Vec::new();
    for replica in &fleet {
        let (id, other) = session_routed_to(&http, &nginx, replica).await;
        // 20 frames through the proxy: every one reaches the replica that
        // holds the session (one history: frame_index counts up).
        for i in 0..20u32 {
            let url = format!("{}/v1/sessions/{id}/frames", nginx.http_base());
            let r = http.post(url).body(jpeg(i)).send().await.unwrap();
            let status = r.status();
            let text = r.text().await.unwrap();
            assert_eq!(status, StatusCode::OK, "frame {i}: {text}");
            let reply: TrackReply = serde_json::from_str(&text).unwrap();
            check_reply(&reply);
            assert_eq!(reply.frame_index, i as u64);
        }
        let url = format!("{}/v1/sessions/{id}/frames/latest.png", nginx.http_base());
        let r = http.get(url).send().await.unwrap();
        assert_eq!(r.status(), StatusCode::OK);
        assert_eq!(r.headers()["content-type"], "image/png");
        routed.push((id, replica.addr.clone()));
        elsewhere.extend(other.into_iter().map(|id| (id, replica.addr.clone())));
    }
    // A session routed away from its replica is never found: every request
    // goes to the same other replica.
    for (id, _) in &elsewhere {
        for _ in 0..5 {
            assert_eq!(probe(&http, &nginx, id).await, "session_not_found");
        }
    }
    // Requests without a session id are spread over the replicas.
    healthz_ok(&http, &nginx, 24).await;

    let log = nginx.access_log_when(|l| l.iter().filter(|l| l["uri"] == "/healthz").count() == 24);
    for (id, holder) in &routed {
        let ups = upstreams_of(&log, id);
        assert_eq!(ups.len(), 22, "{ups:?}");
        assert!(ups.iter().all(|u| u == holder), "{id}: {ups:?}");
    }
    for (id, holder) in &elsewhere {
        let ups = upstreams_of(&log, id);
        assert!(
            ups.len() == 6 && ups.iter().all(|u| u == &ups[0]),
            "{ups:?}"
        );
        assert_ne!(&ups[0], holder);
    }
    let health: Vec<&str> = log
        .iter()
        .filter(|l| l["uri"] == "/healthz")
        .map(|l| l["upstream"].as_str().unwrap())
        .collect();
    for replica in &fleet {
        assert!(
            health.contains(&replica.addr.as_str()),
            "no /healthz reached {}: {health:?}",
            replica.addr
        );
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn websocket_stream_through_the_proxy() {
    let fleet = replicas(2).await;
    let nginx = Nginx::start(&addrs(&fleet));
    let http = reqwest::Client::new();
    let (id, _) = session_routed_to(&http, &nginx, &fleet[1]).await;

    let url = format!("{}/v1/sessions/{id}/stream", nginx.ws_base());
    let (mut ws, resp) = tokio_tungstenite::connect_async(url.as_str())
        .await
        .unwrap();
    assert_eq!(resp.status(), StatusCode::SWITCHING_PROTOCOLS);
    for i in 0..3u32 {
        ws.send(Message::Binary(jpeg(i).into())).await.unwrap();
        let r: TrackReply = serde_json::from_value(next_reply(&mut ws).await).unwrap();
        check_reply(&r);
        assert_eq!(r.frame_index, i as u64);
        assert_eq!(r.session_id.as_deref(), Some(id.as_str()));
        assert_eq!(r.dropped_frames, Some(0));
    }
    // An HTTP frame of the same session, while the stream is open, shares
    // its history: the same replica answers.
    let r = http
        .post(format!("{}/v1/sessions/{id}/frames", nginx.http_base()))
        .body(jpeg(3))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), StatusCode::OK);
    let r: TrackReply = r.json().await.unwrap();
    assert_eq!(r.frame_index, 3);
    ws.close(None).await.unwrap();
    // The replica answers the close; the stream then ends.
    let end = tokio::time::timeout(Duration::from_secs(10), async {
        while let Some(Ok(m)) = ws.next().await {
            if m.is_close() {
                break;
            }
        }
    })
    .await;
    assert!(end.is_ok(), "the stream did not close");

    let log = nginx.access_log_when(|l| l.iter().any(|l| l["status"] == "101"));
    let stream = log.iter().find(|l| l["status"] == "101").unwrap();
    assert_eq!(stream["uri"], format!("/v1/sessions/{id}/stream"));
    assert_eq!(stream["upstream"], fleet[1].addr.as_str());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn https_with_the_made_certificate() {
    let fleet = replicas(1).await;
    let nginx = Nginx::start(&addrs(&fleet));

    let r = nginx.https("GET", "/healthz", None).await;
    assert_eq!(r.status, 200, "{}", r.text());
    assert_eq!(r.json()["status"], "ok");

    // The robot's whole exchange over TLS.
    let body = serde_json::to_vec(&json!({ "instruction": INSTRUCTION })).unwrap();
    let r = nginx
        .https("POST", "/v1/sessions", Some(("application/json", body)))
        .await;
    assert_eq!(r.status, 201, "{}", r.text());
    let id = r.json()["session_id"].as_str().unwrap().to_string();
    let path = format!("/v1/sessions/{id}/frames");
    let r = nginx
        .https("POST", &path, Some(("image/jpeg", jpeg(0))))
        .await;
    assert_eq!(r.status, 200, "{}", r.text());
    assert_eq!(r.json()["frame_index"], 0);

    // A WebSocket upgrade over TLS (wss://) is switched through to the
    // replica (curl sees the 101 and then waits, so it is stopped).
    let ca = nginx.ca_cert_path().display().to_string();
    let url = format!("{}/v1/sessions/{id}/stream", nginx.https_base());
    let out = tokio::process::Command::new(program("curl", "curl"))
        .args([
            "-sS",
            "-m",
            "2",
            "--cacert",
            &ca,
            "-D",
            "-",
            "-o",
            "/dev/null",
        ])
        .args(["-H", "Connection: Upgrade", "-H", "Upgrade: websocket"])
        .args(["-H", "Sec-WebSocket-Version: 13"])
        .args(["-H", "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ=="])
        .arg(&url)
        .output()
        .await
        .unwrap();
    let head = String::from_utf8_lossy(&out.stdout);
    assert!(head.starts_with("HTTP/1.1 101"), "{head}");
    assert!(
        head.to_ascii_lowercase()
            .contains("sec-websocket-accept: s3pplmbitxaq9kygzzhzrbk+xoo="),
        "{head}"
    );

    // The certificate is really checked: without trusting it, curl refuses.
    let url = format!("{}/healthz", nginx.https_base());
    let err = curl(&[&url], None).await.unwrap_err();
    assert!(err.contains("exited with 60"), "{err}");
    // It names localhost as well as 127.0.0.1.
    let url = format!("https://localhost:{}/healthz", nginx.https_port);
    let resolve = format!("localhost:{}:127.0.0.1", nginx.https_port);
    let r = curl(&["--cacert", &ca, "--resolve", &resolve, &url], None)
        .await
        .unwrap();
    assert_eq!(r.status, 200);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_body_over_8_mib_is_refused_by_the_proxy() {
    let fleet = replicas(1).await;
    let nginx = Nginx::start(&addrs(&fleet));
    let http = reqwest::Client::new();
    let id = create(&http, &nginx.http_base()).await;
    let path = format!("/v1/sessions/{id}/frames");
    let limit = ServerConfig::default().max_body_bytes;

    // Refused from Content-Length, before the body is sent, in the
    // replicas' error format, and no replica saw it.
    let addr = format!("127.0.0.1:{}", nginx.http_port);
    let (status, body) = raw_post_head_at(&addr, &path, limit + 1).await;
    assert_eq!(status, 413, "{body}");
    let v: Value = serde_json::from_str(&body).unwrap();
    assert_eq!(v["error"]["code"], "body_too_large");

    // A body of exactly the limit passes the proxy and reaches the replica
    // (which finds it is no image).
    let r = http
        .post(format!("{}{path}", nginx.http_base()))
        .body(vec![0u8; limit])
        .send()
        .await
        .unwrap();
    expect_error(r, StatusCode::BAD_REQUEST, "bad_image").await;

    // (Lines are written as requests end, not always in the order sent.)
    let log = nginx.access_log_when(|l| l.len() == 3);
    let line = |status: &str| log.iter().find(|l| l["status"] == status).unwrap();
    let refused = line("413");
    assert!(
        matches!(refused["upstream"].as_str(), Some("" | "-")),
        "{refused}"
    );
    assert_eq!(line("400")["upstream"], fleet[0].addr.as_str());
}

/// Session creations are limited per robot address at the proxy (the
/// replicas see only the proxy's address): the burst passes, the next is
/// answered 429 in the replicas' format without reaching a replica.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn session_creation_is_limited_per_robot_at_the_proxy() {
    let fleet = replicas(1).await;
    let nginx = Nginx::start(&addrs(&fleet));
    let http = reqwest::Client::new();
    let rate = ServerConfig::default().session_rate;
    // The burst (and what the rate refills meanwhile) passes, then 429.
    let start = Instant::now();
    let mut created = 0;
    let refused = loop {
        let r = http
            .post(format!("{}/v1/sessions", nginx.http_base()))
            .json(&json!({ "instruction": INSTRUCTION }))
            .send()
            .await
            .unwrap();
        if r.status() != StatusCode::CREATED {
            break r;
        }
        created += 1;
        assert!(created <= 2 * rate.burst, "no creation was refused");
    };
    let refill = (start.elapsed().as_secs_f64() * rate.per_minute as f64 / 60.0).ceil() as u32;
    assert!(
        created >= rate.burst && created <= rate.burst + refill,
        "{created} created"
    );
    assert_eq!(refused.headers()["retry-after"], "1");
    expect_error(refused, StatusCode::TOO_MANY_REQUESTS, "rate_limited").await;
    let log = nginx.access_log_when(|l| l.len() == created as usize + 1);
    let line = log.iter().find(|l| l["status"] == "429").unwrap();
    assert!(
        matches!(line["upstream"].as_str(), Some("" | "-")),
        "{line}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_killed_replica_leaves_the_others_serving() {
    let mut fleet = replicas(2).await;
    let nginx = Nginx::start(&addrs(&fleet));
    let http = reqwest::Client::new();
    let dead = fleet[1].addr.clone();
    let alive = fleet[0].addr.clone();
    fleet[1].sigkill().await;

    // New sessions and their frames: every request is answered, by the
    // replica left.
    for i in 0..16u32 {
        let id = create(&http, &nginx.http_base()).await;
        let r = http
            .post(format!("{}/v1/sessions/{id}/frames", nginx.http_base()))
            .body(jpeg(i))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), StatusCode::OK, "{}", r.text().await.unwrap());
    }
    healthz_ok(&http, &nginx, 8).await;

    let log = nginx.access_log_when(|l| l.len() == 40);
    assert!(log.iter().all(|l| l["status"] != "502"), "{log:?}");
    // POSTs (creations or frames) that hashed to the killed replica before
    // it was marked down were moved on: their connection had failed.
    let moved = format!("{dead}, {alive}");
    let summary: Vec<String> = log
        .iter()
        .map(|l| {
            format!(
                "{} {} {} {}",
                l["method"], l["uri"], l["status"], l["upstream"]
            )
        })
        .collect();
    assert!(
        log.iter()
            .any(|l| l["method"] == "POST" && l["upstream"] == moved.as_str()),
        "no POST was moved from the killed replica: {summary:#?}"
    );
    assert!(
        log.iter()
            .all(|l| l["upstream"] == alive.as_str() || l["upstream"] == moved.as_str()),
        "{summary:#?}"
    );
}

/// `proxy_next_upstream error timeout` without `non_idempotent`: a replica
/// that hangs up on a request it has received gets that POST only once (the
/// robot gets 502), while a GET is tried again on the next replica.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_post_that_reached_a_replica_is_not_retried() {
    let fleet = replicas(1).await;
    let hangup = HangUp::start().await;
    let nginx = Nginx::start(&[hangup.addr.clone(), fleet[0].addr.clone()]);
    let http = reqwest::Client::new();

    // Frames for made-up session ids until one is routed to the fake: the
    // real replica answers the others 404.
    let mut id = None;
    for i in 0..40 {
        let sid = format!("probe-{i}");
        let r = http
            .post(format!("{}/v1/sessions/{sid}/frames", nginx.http_base()))
            .body(jpeg(0))
            .send()
            .await
            .unwrap();
        match r.status() {
            StatusCode::NOT_FOUND => continue,
            StatusCode::BAD_GATEWAY => {
                let v: Value = r.json().await.unwrap();
                assert_eq!(v["error"]["code"], "bad_gateway");
                id = Some(sid);
                break;
            }
            s => panic!("unexpected {s}"),
        }
    }
    let id = id.expect("no id of 40 routed to the hang-up replica");
    assert_eq!(hangup.requests(), 1);

    // The same session's GET: the fake hangs up, the real replica answers.
    let url = format!("{}/v1/sessions/{id}/frames/latest.png", nginx.http_base());
    let r = http.get(url).send().await.unwrap();
    expect_error(r, StatusCode::NOT_FOUND, "session_not_found").await;
    assert_eq!(hangup.requests(), 2);

    let log = nginx.access_log_when(|l| upstreams_of(l, &id).len() == 2);
    let ups = upstreams_of(&log, &id);
    assert_eq!(ups[0], hangup.addr, "the POST went to one replica only");
    assert_eq!(ups[1], format!("{}, {}", hangup.addr, fleet[0].addr));
}

/// The redis the fleet tests share sessions through: it answers, stops,
/// comes back on the same port (empty: no persistence), and can hang.
#[test]
fn redis_harness_stops_hangs_and_comes_back() {
    let mut redis = Redis::start();
    assert!(redis.url().starts_with("redis://127.0.0.1:"));
    assert_eq!(redis.command(&["SET", "k", "v"]), Resp::Simple("OK".into()));
    assert_eq!(redis.command(&["GET", "k"]).text().as_deref(), Some("v"));
    assert_eq!(redis.command(&["DBSIZE"]), Resp::Int(1));

    redis.stop();
    assert!(!redis.ping());
    redis.start_again();
    assert!(redis.ping());
    assert_eq!(redis.command(&["DBSIZE"]), Resp::Int(0));

    redis.freeze();
    assert!(!redis.ping(), "a frozen redis answered");
    redis.thaw();
    assert!(redis.ping());
}
