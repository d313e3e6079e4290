//! A fleet on real parts: a private redis and several replicas (in this
//! process, sharing one model, or `trackvla serve` children), checked
//! against a single in-memory server on the same frames.
//!
//! Needs `redis-server` (Debian package `redis-server`); the tests fail,
//! never skip, without it.

mod harness;

use std::time::Duration;

use harness::fleet::Redis;
use harness::*;
use reqwest::StatusCode;
use serde_json::{json, Value};
use trackvla::protocol::TrackReply;
use trackvla::server::ServerConfig;
use trackvla::store::StoreConfig;

/// Waypoint tolerance between replicas and the single server (m / rad).
const TOL: f32 = 1e-4;

fn store_config(redis: &Redis) -> StoreConfig {
    let dir = root().join("weights/tiny");
    StoreConfig {
        url: redis.url(),
        namespace: trackvla::model::fingerprint(
            &dir.display().to_string(),
            candle_core::DType::F32,
            None,
            0,
            "cpu",
        )
        .unwrap(),
        ttl: Duration::from_secs(300),
        max_sessions: 64,
        window: model().config.history_frames,
        lease: Duration::from_secs(3),
        timeout: Duration::from_millis(300),
    }
}

/// An in-process replica named `name` on the store.
async fn replica(redis: &Redis, name: &str) -> Server {
    Server::start(ServerConfig {
        store: Some(store_config(redis)),
        replica_id: name.into(),
        ..ServerConfig::default()
    })
    .await
}

fn session_body() -> Value {
    json!({"instruction": INSTRUCTION, "zero_noise": true})
}

/// The replies of one in-memory server to `frames`, in order.
async fn reference(frames: &[Vec<u8>]) -> Vec<TrackReply> {
    let s = Server::default().await;
    let id = s.session(session_body()).await;
    let mut out = Vec::new();
    for f in frames {
        out.push(s.good_frame(&id, f.clone()).await);
    }
    out
}

fn frames(n: u32) -> Vec<Vec<u8>> {
    (0..n).map(jpeg).collect()
}

fn assert_same(got: &TrackReply, want: &TrackReply, what: &str) {
    assert_eq!(got.frame_index, want.frame_index, "{what}: frame index");
    assert_eq!(got.anchor, want.anchor, "{what}: anchor");
    assert_eq!(
        got.waypoints.len(),
        want.waypoints.len(),
        "{what}: waypoints"
    );
    assert!(!want.waypoints.is_empty());
    for (a, b) in got
        .waypoints
        .iter()
        .flatten()
        .zip(want.waypoints.iter().flatten())
    {
        assert!((a - b).abs() <= TOL, "{what}: waypoint {a} vs {b}");
    }
}

async fn post(
    http: &reqwest::Client,
    base: &str,
    id: &str,
    frame: Vec<u8>,
    key: Option<&str>,
) -> reqwest::Response {
    let mut req = http
        .post(format!("{base}/v1/sessions/{id}/frames"))
        .body(frame);
    if let Some(k) = key {
        req = req.header("idempotency-key", k);
    }
    req.send().await.unwrap()
}

async fn reply(r: reqwest::Response) -> (String, TrackReply) {
    let status = r.status();
    let replica = r
        .headers()
        .get("x-trackvla-replica")
        .and_then(|v| v.to_str().ok())
        .unwrap_or("")
        .to_string();
    let text = r.text().await.unwrap();
    assert_eq!(status, StatusCode::OK, "{text}");
    (replica, serde_json::from_str(&text).unwrap())
}

async fn health(s: &Server) -> Value {
    get_json(&s.http, &s.url("/healthz")).await
}

async fn get_json(http: &reqwest::Client, url: &str) -> Value {
    http.get(url).send().await.unwrap().json().await.unwrap()
}

/// POST /v1/sessions at `base` (zero noise) → the raw response.
async fn create_at(http: &reqwest::Client, base: &str) -> reqwest::Response {
    http.post(format!("{base}/v1/sessions"))
        .json(&session_body())
        .send()
        .await
        .unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn any_replica_answers_any_frame_exactly_as_one_server() {
    let frames = frames(40);
    let want = reference(&frames).await;
    let redis = Redis::start();
    let reps = [
        replica(&redis, "a").await,
        replica(&redis, "b").await,
        replica(&redis, "c").await,
    ];
    let id = reps[0].session(session_body()).await;
    let mut seen = std::collections::HashSet::new();
    for (i, f) in frames.iter().enumerate() {
        // Round robin, with runs on one replica (cache hits) in between.
        let r = &reps[(i / 3 + i) % 3];
        let (who, got) = reply(post(&r.http, &r.base, &id, f.clone(), None).await).await;
        seen.insert(who);
        assert_same(&got, &want[i], &format!("frame {i}"));
    }
    assert_eq!(seen.len(), 3, "every replica answered: {seen:?}");
    let m = reps[1].metrics().await;
    assert!(m.contains("trackvla_sessions_loaded_total"), "{m}");
    let hits = metric(&m, "trackvla_session_cache_total{result=\"hit\"}");
    let misses = metric(&m, "trackvla_session_cache_total{result=\"miss\"}");
    assert!(hits > 0.0 && misses > 0.0, "b had hits and misses: {m}");
}

/// The value of the sample named exactly `name` in a metrics page.
fn metric(page: &str, name: &str) -> f64 {
    page.lines()
        .find_map(|l| l.strip_prefix(name).and_then(|v| v.trim().parse().ok()))
        .unwrap_or_else(|| panic!("no {name} in:\n{page}"))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_retried_frame_is_answered_again_not_counted_twice() {
    let frames = frames(3);
    let want = reference(&frames).await;
    let redis = Redis::start();
    let (a, b) = (replica(&redis, "a").await, replica(&redis, "b").await);
    let id = a.session(session_body()).await;
    let (_, r0) = reply(post(&a.http, &a.base, &id, frames[0].clone(), Some("f0")).await).await;
    // The robot did not get the reply (say A died after answering) and sends
    // the same frame, same key, through another replica.
    let (who, again) =
        reply(post(&b.http, &b.base, &id, frames[0].clone(), Some("f0")).await).await;
    assert_eq!(who, "b");
    assert_eq!(again, r0, "the stored reply, whole");
    let (_, r1) = reply(post(&b.http, &b.base, &id, frames[1].clone(), Some("f1")).await).await;
    assert_same(&r1, &want[1], "next frame after the retry");
    let (_, r2) = reply(post(&a.http, &a.base, &id, frames[2].clone(), None).await).await;
    assert_same(&r2, &want[2], "a frame without a key");
    // One server alone honours keys too.
    let one = Server::default().await;
    let id = one.session(session_body()).await;
    let (_, x) = reply(post(&one.http, &one.base, &id, frames[0].clone(), Some("k")).await).await;
    let (_, y) = reply(post(&one.http, &one.base, &id, frames[0].clone(), Some("k")).await).await;
    assert_eq!(x, y);
    let (_, z) = reply(post(&one.http, &one.base, &id, frames[1].clone(), Some("k2")).await).await;
    assert_same(&z, &want[1], "single server after a retry");
    let bad = post(
        &one.http,
        &one.base,
        &id,
        frames[1].clone(),
        Some(&"x".repeat(200)),
    )
    .await;
    expect_error(bad, StatusCode::BAD_REQUEST, "invalid_input").await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn concurrent_frames_on_two_replicas_get_unique_ordered_indices() {
    let frames = frames(12);
    let redis = Redis::start();
    let (a, b) = (replica(&redis, "a").await, replica(&redis, "b").await);
    let id = a.session(session_body()).await;
    let mut tasks = Vec::new();
    for (i, f) in frames.iter().enumerate() {
        let (http, base) = if i % 2 == 0 {
            (a.http.clone(), a.base.clone())
        } else {
            (b.http.clone(), b.base.clone())
        };
        let (id, f) = (id.clone(), f.clone());
        tasks.push(tokio::spawn(async move {
            let r = post(&http, &base, &id, f, None).await;
            let status = r.status();
            let text = r.text().await.unwrap();
            (i, status, text)
        }));
    }
    let mut answered = Vec::new();
    for t in tasks {
        let (i, status, text) = t.await.unwrap();
        match status {
            StatusCode::OK => {
                let r: TrackReply = serde_json::from_str(&text).unwrap();
                answered.push((r.frame_index, i, r));
            }
            // Each replica holds at most two of a session's frames at once.
            StatusCode::SERVICE_UNAVAILABLE => assert!(text.contains("session_busy"), "{text}"),
            s => panic!("frame {i}: {s} {text}"),
        }
    }
    answered.sort_by_key(|(idx, _, _)| *idx);
    let idx: Vec<u64> = answered.iter().map(|(x, _, _)| *x).collect();
    assert_eq!(
        idx,
        (0..answered.len() as u64).collect::<Vec<_>>(),
        "unique, gap-free"
    );
    assert!(answered.len() >= 4, "most frames answered: {idx:?}");
    // Each frame saw the history through the frame before it: one server
    // fed the frames in index order answers the same.
    let order: Vec<Vec<u8>> = answered
        .iter()
        .map(|(_, i, _)| frames[*i].clone())
        .collect();
    let want = reference(&order).await;
    for ((_, i, got), w) in answered.iter().zip(&want) {
        assert_same(got, w, &format!("frame {i}"));
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn instruction_changed_on_one_replica_is_used_by_the_next_frame_on_another() {
    use futures_util::SinkExt;
    use tokio_tungstenite::tungstenite::Message;
    let frames = frames(3);
    let other = "follow the woman with the umbrella";
    let change = Message::Text(json!({ "instruction": other }).to_string().into());
    // Reference, on one server: frame 0, then frame 1 under the new
    // instruction (sent before it on the stream), then frame 2.
    let one = Server::default().await;
    let rid = one.session(session_body()).await;
    let mut want = vec![one.good_frame(&rid, frames[0].clone()).await];
    let mut ws = ws_open(&one.ws_base, &rid).await;
    ws.send(change.clone()).await.unwrap();
    ws.send(Message::Binary(frames[1].clone().into()))
        .await
        .unwrap();
    want.push(serde_json::from_value(next_reply(&mut ws).await).unwrap());
    want.push(one.good_frame(&rid, frames[2].clone()).await);
    let plain = reference(&frames).await;
    assert!(
        (want[1].score - plain[1].score).abs() > 1e-6,
        "the instruction changes the answer, so the check below can fail"
    );

    let redis = Redis::start();
    let (a, b) = (replica(&redis, "a").await, replica(&redis, "b").await);
    let id = a.session(session_body()).await;
    let (_, r0) = reply(post(&b.http, &b.base, &id, frames[0].clone(), None).await).await;
    assert_same(&r0, &want[0], "frame 0 on b");
    // The change on a, with no frame there: b's next frame uses it.
    let mut ws = ws_open(&a.ws_base, &id).await;
    ws.send(change).await.unwrap();
    let meta = format!("trackvla:{}:meta:{id}", store_config(&redis).namespace);
    let mut landed = false;
    for _ in 0..200 {
        if redis
            .command(&["HGET", &meta, "instruction"])
            .text()
            .as_deref()
            == Some(other)
        {
            landed = true;
            break;
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    assert!(landed, "the change reached the store");
    let (_, r1) = reply(post(&b.http, &b.base, &id, frames[1].clone(), None).await).await;
    assert_same(&r1, &want[1], "frame 1 on b after the change on a");
    assert!((r1.score - want[1].score).abs() <= TOL);
    // And a's stream goes on from b's frame.
    ws.send(Message::Binary(frames[2].clone().into()))
        .await
        .unwrap();
    let r2: TrackReply = serde_json::from_value(next_reply(&mut ws).await).unwrap();
    assert_same(&r2, &want[2], "frame 2 on a's stream");
}

async fn ws_open(ws_base: &str, id: &str) -> Ws {
    let url = format!("{ws_base}/v1/sessions/{id}/stream");
    tokio_tungstenite::connect_async(url.as_str())
        .await
        .unwrap()
        .0
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn with_the_store_down_a_replica_serves_its_sessions_and_writes_them_back() {
    let frames = frames(8);
    let want = reference(&frames).await;
    let mut redis = Redis::start();
    let (a, b) = (replica(&redis, "a").await, replica(&redis, "b").await);
    let id = a.session(session_body()).await;
    let other = a.session(session_body()).await;
    for i in 0..3 {
        let (_, r) = reply(post(&a.http, &a.base, &id, frames[i].clone(), None).await).await;
        assert_same(&r, &want[i], &format!("frame {i}"));
    }
    // a created `other`, b answered its frame: b holds it fresh, a does not.
    let (_, o0) = reply(post(&b.http, &b.base, &other, frames[0].clone(), None).await).await;
    assert_same(&o0, &want[0], "other, frame 0");
    redis.stop();
    // a answered `id` last: it goes on, indices continuing.
    for i in 3..6 {
        let (_, r) = reply(post(&a.http, &a.base, &id, frames[i].clone(), None).await).await;
        assert_same(&r, &want[i], &format!("frame {i} with the store down"));
    }
    let h = health(&a).await;
    assert_eq!(h["status"], "degraded", "{h}");
    assert!(h["reason"].as_str().unwrap_or("").contains("store"), "{h}");
    // b cannot know `id` is current; a does not hold `other` fresh: 503, not 404.
    let r = post(&b.http, &b.base, &id, frames[6].clone(), None).await;
    assert!(r.headers().contains_key("retry-after"));
    expect_error(r, StatusCode::SERVICE_UNAVAILABLE, "store_unavailable").await;
    let r = post(&a.http, &a.base, &other, frames[1].clone(), None).await;
    expect_error(r, StatusCode::SERVICE_UNAVAILABLE, "store_unavailable").await;
    let (_, o1) = reply(post(&b.http, &b.base, &other, frames[1].clone(), None).await).await;
    assert_same(&o1, &want[1], "other, frame 1 on b with the store down");
    let r = a
        .http
        .post(a.url("/v1/sessions"))
        .json(&session_body())
        .send()
        .await
        .unwrap();
    expect_error(r, StatusCode::SERVICE_UNAVAILABLE, "store_unavailable").await;
    // DELETE needs the store: refused, and the session lives on.
    let r = a
        .http
        .delete(a.url(&format!("/v1/sessions/{id}")))
        .send()
        .await
        .unwrap();
    expect_error(r, StatusCode::SERVICE_UNAVAILABLE, "store_unavailable").await;
    // The store is back (empty: it kept nothing on disk). a's next frame may
    // come before its write-back does: it recreates the session either way.
    redis.start_again();
    let (_, r) = reply(post(&a.http, &a.base, &id, frames[6].clone(), None).await).await;
    assert_same(&r, &want[6], "frame 6, at once after the restart");
    wait_ok(&a).await;
    let m = a.metrics().await;
    assert!(
        metric(&m, "trackvla_store_write_backs_total{result=\"ok\"}") >= 1.0,
        "{m}"
    );
    assert!(m.contains("trackvla_store_errors_total{op="), "{m}");
    // Each answers the other's session with the history kept meanwhile.
    for i in 7..8 {
        let (_, r) = reply(post(&b.http, &b.base, &id, frames[i].clone(), None).await).await;
        assert_same(
            &r,
            &want[i],
            &format!("frame {i} on b after the write-back"),
        );
    }
    wait_ok(&b).await;
    let (_, o2) = reply(post(&a.http, &a.base, &other, frames[2].clone(), None).await).await;
    assert_same(&o2, &want[2], "other, frame 2 on a after b's write-back");
}

/// Waits until `s` is no longer degraded (the store back, write-backs done).
async fn wait_ok(s: &Server) {
    for _ in 0..100 {
        if health(s).await["status"] == "ok" {
            return;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    panic!("{} still degraded: {}", s.base, health(s).await);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn the_store_password_works_and_never_shows() {
    const PW: &str = "s3cret-store-pw";
    let redis = Redis::with_password(PW);
    let url = redis.url();
    let envs = [("TRACKVLA_SESSION_STORE", url.as_str())];
    let a = spawn_serve(&["--replica-id", "a"], &envs).await;
    let http = reqwest::Client::new();
    let base = format!("http://{}", a.addr);
    let r = create_at(&http, &base).await;
    assert_eq!(r.headers()["x-trackvla-replica"], "a");
    let r = created(r).await;
    let id = r["session_id"].as_str().unwrap().to_string();
    let (_, first) = reply(post(&http, &base, &id, jpeg(0), None).await).await;
    assert_eq!(first.frame_index, 0);
    let health: Value = get_json(&http, &format!("{base}/healthz")).await;
    assert_eq!(health["session_store"], "redis");
    let metrics = http
        .get(format!("{base}/metrics"))
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    // A wrong password: the replica starts degraded and says so, still without the secret.
    let wrong = url.replace(PW, "not-the-password");
    let b = spawn_serve(&[], &[("TRACKVLA_SESSION_STORE", wrong.as_str())]).await;
    let bbase = format!("http://{}", b.addr);
    // Degraded before any request has tried the store (it is probed).
    tokio::time::sleep(Duration::from_millis(600)).await;
    let bh: Value = get_json(&http, &format!("{bbase}/healthz")).await;
    assert_eq!(bh["status"], "degraded", "{bh}");
    let r = create_at(&http, &bbase).await;
    assert_eq!(r.status(), StatusCode::SERVICE_UNAVAILABLE);
    let refused = r.text().await.unwrap();
    assert!(refused.contains("store_unavailable"), "{refused}");
    let help = std::process::Command::new(env!("CARGO_BIN_EXE_trackvla"))
        .args(["serve", "--help"])
        .env("TRACKVLA_SESSION_STORE", &url)
        .output()
        .unwrap();
    let help = String::from_utf8_lossy(&help.stdout).to_string();
    assert!(help.contains("--session-store"), "{help}");
    for (what, text) in [
        ("log", a.log()),
        ("other log", b.log()),
        ("metrics", metrics),
        ("health", bh.to_string()),
        ("refusal", refused),
        ("help", help),
    ] {
        assert!(
            !text.contains(PW) && !text.contains("not-the-password"),
            "{what} shows the password:\n{text}"
        );
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn replicas_of_different_models_do_not_share_sessions() {
    let redis = Redis::start();
    let url = redis.url();
    let envs = [("TRACKVLA_SESSION_STORE", url.as_str())];
    let f32_replica = spawn_serve(&[], &envs).await;
    let f16_replica = spawn_serve(&["--dtype", "f16"], &envs).await;
    let http = reqwest::Client::new();
    let id = {
        let r = http
            .post(format!("http://{}/v1/sessions", f32_replica.addr))
            .json(&session_body())
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), StatusCode::CREATED);
        r.json::<Value>().await.unwrap()["session_id"]
            .as_str()
            .unwrap()
            .to_string()
    };
    let r = post(
        &http,
        &format!("http://{}", f16_replica.addr),
        &id,
        jpeg(0),
        None,
    )
    .await;
    expect_error(r, StatusCode::NOT_FOUND, "session_not_found").await;
    let (_, ok) = reply(
        post(
            &http,
            &format!("http://{}", f32_replica.addr),
            &id,
            jpeg(0),
            None,
        )
        .await,
    )
    .await;
    assert_eq!(ok.frame_index, 0);
}

/// Asserts a 201 (showing the body otherwise) and passes the response on.
async fn created(r: reqwest::Response) -> Value {
    let status = r.status();
    let text = r.text().await.unwrap();
    assert_eq!(status, StatusCode::CREATED, "{text}");
    serde_json::from_str(&text).unwrap()
}

fn replica_of(r: &reqwest::Response) -> String {
    r.headers()
        .get("x-trackvla-replica")
        .and_then(|v| v.to_str().ok())
        .unwrap_or("")
        .to_string()
}

/// A WebSocket through the proxy, with the replica that took it.
async fn ws_through(nginx: &harness::fleet::Nginx, id: &str) -> (Ws, String) {
    let url = format!("{}/v1/sessions/{id}/stream", nginx.ws_base());
    let (ws, resp) = tokio_tungstenite::connect_async(url.as_str())
        .await
        .unwrap();
    let who = resp
        .headers()
        .get("x-trackvla-replica")
        .and_then(|v| v.to_str().ok())
        .unwrap_or("")
        .to_string();
    (ws, who)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_robot_streams_through_nginx_and_outlives_the_replicas_that_served_it() {
    use futures_util::SinkExt;
    use harness::fleet::{addrs, spawn_replicas, Nginx};
    use tokio_tungstenite::tungstenite::Message;
    let frames = frames(40);
    let want = reference(&frames).await;
    let redis = Redis::start();
    let url = redis.url();
    let mut fleet = spawn_replicas(3, &["--session-store", &url], &[]).await;
    let nginx = Nginx::start(&addrs(&fleet));
    let http = reqwest::Client::new();
    let base = nginx.http_base();
    let r = create_at(&http, &base).await;
    let id = created(r).await["session_id"].as_str().unwrap().to_string();
    let kill = |fleet: &mut Vec<Child>, who: &str| {
        let i = fleet.iter().position(|c| c.addr == who).expect("a replica");
        fleet.remove(i)
    };
    // Frames 0–14 over HTTP: one replica holds the session (affinity).
    let mut holder = String::new();
    for i in 0..15 {
        let r = post(&http, &base, &id, frames[i].clone(), None).await;
        let who = replica_of(&r);
        let (_, got) = reply(r).await;
        assert_same(&got, &want[i], &format!("frame {i} over HTTP"));
        assert!(
            holder.is_empty() || holder == who,
            "affinity: {holder} then {who}"
        );
        holder = who;
    }
    // Frames 15–20 over a WebSocket, then its replica is killed (SIGKILL).
    let (mut ws, who) = ws_through(&nginx, &id).await;
    assert_eq!(who, holder, "the stream reaches the same replica");
    for i in 15..21 {
        ws.send(Message::Binary(frames[i].clone().into()))
            .await
            .unwrap();
        let got: TrackReply = serde_json::from_value(next_reply(&mut ws).await).unwrap();
        assert_same(&got, &want[i], &format!("frame {i} over the stream"));
    }
    kill(&mut fleet, &holder).sigkill().await;
    // The robot sees its stream end, reconnects through the proxy, resumes.
    let ended = tokio::time::timeout(Duration::from_secs(10), async {
        use futures_util::StreamExt;
        loop {
            match ws.next().await {
                None | Some(Err(_)) | Some(Ok(Message::Close(_))) => return,
                Some(Ok(_)) => {}
            }
        }
    })
    .await;
    assert!(ended.is_ok(), "the stream of a killed replica ends");
    let (mut ws, second) = ws_through(&nginx, &id).await;
    assert_ne!(second, holder, "another replica took the stream");
    assert!(!second.is_empty());
    for i in 21..30 {
        ws.send(Message::Binary(frames[i].clone().into()))
            .await
            .unwrap();
        let got: TrackReply = serde_json::from_value(next_reply(&mut ws).await).unwrap();
        assert_same(&got, &want[i], &format!("frame {i} after the failover"));
    }
    drop(ws);
    // Frame 30 over HTTP with a key; its replica is killed while it may be
    // in flight. Whether it died before or after storing the frame, the
    // retry (same key) is answered as frame 30, counted once.
    let in_flight = {
        let (http, base, id, f) = (http.clone(), base.clone(), id.clone(), frames[30].clone());
        tokio::spawn(async move { post(&http, &base, &id, f, Some("frame-30")).await })
    };
    tokio::time::sleep(Duration::from_millis(20)).await;
    kill(&mut fleet, &second).sigkill().await;
    let first_try = in_flight.await.unwrap();
    let status = first_try.status();
    assert!(
        status == StatusCode::OK || status.is_server_error(),
        "first try: {status}"
    );
    let r = post(&http, &base, &id, frames[30].clone(), Some("frame-30")).await;
    let last = replica_of(&r);
    let (_, got) = reply(r).await;
    assert_same(&got, &want[30], "frame 30, retried");
    assert_eq!(last, fleet[0].addr, "the last replica standing");
    for i in 31..40 {
        let (who, got) = reply(post(&http, &base, &id, frames[i].clone(), None).await).await;
        assert_eq!(who, last);
        assert_same(&got, &want[i], &format!("frame {i} on the last replica"));
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn the_session_cap_is_the_fleets_and_stored_sessions_expire() {
    let redis = Redis::start();
    let config = |name: &str, ttl_ms: u64| ServerConfig {
        store: Some(StoreConfig {
            max_sessions: 2,
            ttl: Duration::from_millis(ttl_ms),
            ..store_config(&redis)
        }),
        session_ttl: Duration::from_millis(ttl_ms),
        max_sessions: 2,
        replica_id: name.into(),
        ..ServerConfig::default()
    };
    let a = Server::start(config("a", 1500)).await;
    let b = Server::start(config("b", 1500)).await;
    let first = a.session(session_body()).await;
    let _second = b.session(session_body()).await;
    // Each replica holds one session; the fleet holds two: the cap.
    for s in [&a, &b] {
        let r = s
            .http
            .post(s.url("/v1/sessions"))
            .json(&session_body())
            .send()
            .await
            .unwrap();
        assert!(r.headers().contains_key("retry-after"));
        expect_error(r, StatusCode::SERVICE_UNAVAILABLE, "session_limit").await;
    }
    // Every key of a session lives for the TTL.
    reply(post(&a.http, &a.base, &first, jpeg(0), None).await).await;
    let keys = redis.command(&["KEYS", &format!("*{first}")]);
    let harness::fleet::Resp::Array(Some(keys)) = keys else {
        panic!("KEYS: {keys:?}")
    };
    assert_eq!(keys.len(), 2, "meta and history: {keys:?}");
    for k in keys {
        let k = k.text().unwrap();
        let ttl = redis.command(&["PTTL", &k]).text().unwrap();
        let ttl: i64 = ttl.parse().unwrap();
        assert!(ttl > 0 && ttl <= 1500, "{k}: PTTL {ttl}");
    }
    // Idle past the TTL: gone on every replica, and the cap has room again.
    tokio::time::sleep(Duration::from_millis(1800)).await;
    let r = post(&b.http, &b.base, &first, jpeg(1), None).await;
    expect_error(r, StatusCode::NOT_FOUND, "session_not_found").await;
    let _third = b.session(session_body()).await;
}

/// The store's scripts, driven directly: what no sequence of requests can
/// time reliably.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn store_scripts_keep_leases_exclusive_and_deleted_sessions_deleted() {
    use trackvla::model::{HistoryFrame, Noise};
    use trackvla::store::{Begin, Commit, NewFrame, Snapshot, Store, WriteBack};
    let redis = Redis::start();
    let store = Store::connect(StoreConfig {
        window: 2,
        ..store_config(&redis)
    })
    .unwrap();
    let dev = candle_core::Device::Cpu;
    let frame =
        |v: f32| HistoryFrame::new(&candle_core::Tensor::full(v, (4, 8), &dev).unwrap()).unwrap();
    let now = trackvla::store::now_ms();
    let id = "0123456789abcdef0123456789abcdef";
    store.create(id, "follow", &Noise::Zero, now).await.unwrap();
    // One lease at a time.
    assert_eq!(
        store.begin(id, "t1", None, now).await.unwrap(),
        Begin::Ready { version: 1 }
    );
    assert!(matches!(
        store.begin(id, "t2", None, now).await.unwrap(),
        Begin::Busy { .. }
    ));
    // A write-back from another replica waits for the lease.
    let f0 = frame(0.0);
    let snap = |token: &'static str, seen: u64, uncertain: Option<&'static str>| Snapshot {
        seen_version: seen,
        token,
        uncertain_commit: uncertain,
        instruction: "follow",
        noise: &Noise::Zero,
        created_ms: now,
        next_index: 9,
        last_reply: None,
        history: vec![&f0],
    };
    assert_eq!(
        store.write_back(id, snap("t2", 1, None)).await.unwrap(),
        WriteBack::Busy
    );
    let f1 = frame(1.0);
    let commit = |token: &'static str, expected| NewFrame {
        token,
        expected_version: expected,
        next_index: 1,
        tokens: &f1,
        reply: None,
    };
    assert_eq!(
        store.commit(id, commit("t1", 1)).await.unwrap(),
        Commit::Done {
            version: 2,
            clean: true
        }
    );
    assert_eq!(
        store.commit(id, commit("t1", 2)).await.unwrap(),
        Commit::Lost,
        "lease freed"
    );
    // A copy that saw version 1 cannot overwrite version 2 ...
    assert_eq!(
        store.write_back(id, snap("t3", 1, None)).await.unwrap(),
        WriteBack::Conflict
    );
    // ... unless version 2 is its own commit whose reply it lost.
    assert_eq!(
        store
            .write_back(id, snap("t3", 1, Some("t1")))
            .await
            .unwrap(),
        WriteBack::Done(3)
    );
    let s = store
        .load(id, candle_core::DType::F32, &dev)
        .await
        .unwrap()
        .unwrap();
    assert_eq!((s.version, s.next_index, s.history.len()), (3, 9, 1));
    // Deleted stays deleted: no write-back brings it back.
    assert!(store.delete(id).await.unwrap());
    assert_eq!(
        store.write_back(id, snap("t4", 3, None)).await.unwrap(),
        WriteBack::Conflict
    );
    assert!(store
        .load(id, candle_core::DType::F32, &dev)
        .await
        .unwrap()
        .is_none());
    // A session the store lost (expired, or a restart) is recreated by a
    // write-back with a version far from any a stale copy could hold.
    let lost = "fedcba9876543210fedcba9876543210";
    match store.write_back(lost, snap("t5", 7, None)).await.unwrap() {
        WriteBack::Done(v) => assert!(v > 7 + (1 << 19), "version {v}"),
        other => panic!("{other:?}"),
    }
    // The window trims the history.
    assert!(matches!(
        store.begin(lost, "t6", None, now).await.unwrap(),
        Begin::Ready { .. }
    ));
    let v = store.version(lost).await.unwrap().unwrap();
    for token in ["t6"] {
        let f = NewFrame {
            token,
            expected_version: v,
            next_index: 10,
            tokens: &f1,
            reply: None,
        };
        store.commit(lost, f).await.unwrap();
    }
    assert!(matches!(
        store.begin(lost, "t7", None, now).await.unwrap(),
        Begin::Ready { .. }
    ));
    let v = store.version(lost).await.unwrap().unwrap();
    let f = NewFrame {
        token: "t7",
        expected_version: v,
        next_index: 11,
        tokens: &f1,
        reply: None,
    };
    store.commit(lost, f).await.unwrap();
    let s = store
        .load(lost, candle_core::DType::F32, &dev)
        .await
        .unwrap()
        .unwrap();
    assert_eq!(s.history.len(), 2, "window 2");
}
