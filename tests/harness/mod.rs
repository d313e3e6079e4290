//! The server harness shared by the HTTP tests: one model loaded once, a
//! server per test on 127.0.0.1:0 driven by reqwest and tokio-tungstenite,
//! and helpers for frames, forms and expected errors.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::sync::{Arc, OnceLock};
use std::time::Duration;

use futures_util::StreamExt;
use image::{ImageFormat, Rgb, RgbImage};
use reqwest::multipart::{Form, Part};
use reqwest::StatusCode;
use serde_json::Value;
use tokio::net::TcpListener;
use tokio::sync::oneshot;
use tokio_tungstenite::tungstenite::Message;

use trackvla::model::loader::{load_model, LoadOptions};
use trackvla::model::TrackVla;
use trackvla::protocol::{ErrorReply, TrackReply};
use trackvla::server::{run, AppState, ServerConfig};

pub mod fleet;

pub const INSTRUCTION: &str = "follow the man in the red jacket";

pub fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

pub fn model() -> Arc<TrackVla> {
    static MODEL: OnceLock<Arc<TrackVla>> = OnceLock::new();
    MODEL
        .get_or_init(|| {
            let dir = root().join("weights/tiny");
            let m = load_model(&dir.display().to_string(), &LoadOptions::default());
            Arc::new(m.unwrap_or_else(|e| panic!("loading weights/tiny: {e}")))
        })
        .clone()
}

/// A server on 127.0.0.1:0 with its own state; shut down on drop.
pub struct Server {
    pub base: String,
    pub ws_base: String,
    pub state: AppState,
    stop: Option<oneshot::Sender<()>>,
    task: Option<tokio::task::JoinHandle<std::io::Result<()>>>,
    pub http: reqwest::Client,
}

impl Server {
    pub async fn start(config: ServerConfig) -> Self {
        let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        let state = AppState::new(model(), config).unwrap();
        let (stop, rx) = oneshot::channel::<()>();
        let task = tokio::spawn(run(listener, state.clone(), async move {
            let _ = rx.await;
        }));
        Self {
            base: format!("http://{addr}"),
            ws_base: format!("ws://{addr}"),
            state,
            stop: Some(stop),
            task: Some(task),
            http: reqwest::Client::new(),
        }
    }

    pub async fn default() -> Self {
        Self::start(ServerConfig::default()).await
    }

    pub fn url(&self, path: &str) -> String {
        format!("{}{path}", self.base)
    }

    /// Creates a session and returns its id.
    pub async fn session(&self, body: Value) -> String {
        let r = self
            .http
            .post(self.url("/v1/sessions"))
            .json(&body)
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), StatusCode::CREATED);
        let v: Value = r.json().await.unwrap();
        v["session_id"].as_str().unwrap().to_string()
    }

    pub async fn frame(&self, id: &str, bytes: Vec<u8>) -> reqwest::Response {
        self.http
            .post(self.url(&format!("/v1/sessions/{id}/frames")))
            .body(bytes)
            .send()
            .await
            .unwrap()
    }

    pub async fn good_frame(&self, id: &str, bytes: Vec<u8>) -> TrackReply {
        let r = self.frame(id, bytes).await;
        let status = r.status();
        let text = r.text().await.unwrap();
        assert_eq!(status, StatusCode::OK, "{text}");
        serde_json::from_str(&text).unwrap()
    }

    pub async fn metrics(&self) -> String {
        let r = self.http.get(self.url("/metrics")).send().await.unwrap();
        assert_eq!(r.status(), StatusCode::OK);
        r.text().await.unwrap()
    }

    /// Triggers shutdown and waits for `run` to return.
    pub async fn shutdown(mut self) -> std::io::Result<()> {
        if let Some(s) = self.stop.take() {
            let _ = s.send(());
        }
        match self.task.take() {
            Some(t) => t.await.unwrap(),
            None => Ok(()),
        }
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        if let Some(s) = self.stop.take() {
            let _ = s.send(());
        }
    }
}

/// A small synthetic frame, different for each `i`.
pub fn frame_image(i: u32, w: u32, h: u32) -> RgbImage {
    RgbImage::from_fn(w, h, |x, y| {
        Rgb([
            ((x * 3 + i * 17) % 256) as u8,
            ((y * 5 + i * 29) % 256) as u8,
            (((x + y) * 2 + i * 7) % 256) as u8,
        ])
    })
}

pub fn encode(img: &RgbImage, format: ImageFormat) -> Vec<u8> {
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, format).unwrap();
    out.into_inner()
}

pub fn jpeg(i: u32) -> Vec<u8> {
    encode(&frame_image(i, 96, 72), ImageFormat::Jpeg)
}

pub fn png(i: u32) -> Vec<u8> {
    encode(&frame_image(i, 80, 60), ImageFormat::Png)
}

pub fn fixture_frame(i: usize) -> PathBuf {
    root().join(format!("tests/fixtures/frames/{i:03}.png"))
}

/// Checks a well-formed tracking reply for the tiny model.
pub fn check_reply(r: &TrackReply) {
    assert_eq!(r.waypoints.len(), 10);
    assert!(r.waypoints.iter().flatten().all(|v| v.is_finite()));
    assert!((r.dt - 0.2).abs() < 1e-6);
    assert!(r.anchor < 40);
    assert!(r.score.is_finite());
    let t = &r.timing_ms;
    assert!(t.vision > 0.0 && t.llm > 0.0 && t.action > 0.0);
    assert!(t.total >= t.vision + t.llm);
}

/// Asserts status and error code, returns the message.
pub async fn expect_error(r: reqwest::Response, status: StatusCode, code: &str) -> String {
    assert_eq!(r.status(), status, "expected {status} {code}");
    let e: ErrorReply = r.json().await.unwrap();
    assert_eq!(e.error.code, code, "message: {}", e.error.message);
    assert!(!e.error.message.is_empty());
    e.error.message
}

pub fn track_form(instruction: &str, frames: Vec<Vec<u8>>) -> Form {
    let mut f = Form::new().text("instruction", instruction.to_string());
    for (i, b) in frames.into_iter().enumerate() {
        f = f.part("frame", Part::bytes(b).file_name(format!("{i}.png")));
    }
    f
}

/// Sends only the head of a POST announcing `len` body bytes; returns the
/// status and body of the response.
pub async fn raw_post_head(s: &Server, path: &str, len: usize) -> (u16, String) {
    raw_post_head_at(s.base.trim_start_matches("http://"), path, len).await
}

/// [`raw_post_head`] to any `host:port` (a replica, a proxy).
pub async fn raw_post_head_at(addr: &str, path: &str, len: usize) -> (u16, String) {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let mut tcp = tokio::net::TcpStream::connect(addr).await.unwrap();
    let head = format!(
        "POST {path} HTTP/1.1\r\nHost: {addr}\r\nContent-Type: image/jpeg\r\nContent-Length: {len}\r\n\r\n"
    );
    tcp.write_all(head.as_bytes()).await.unwrap();
    // Read the response head and its Content-Length body; the server may
    // keep the connection open, so don't wait for EOF.
    let mut buf = Vec::new();
    let read = tokio::time::timeout(Duration::from_secs(10), async {
        let mut chunk = [0u8; 4096];
        loop {
            let text = String::from_utf8_lossy(&buf).to_string();
            if let Some((head, body)) = text.split_once("\r\n\r\n") {
                let want = head
                    .lines()
                    .find_map(|l| {
                        let (k, v) = l.split_once(':')?;
                        k.eq_ignore_ascii_case("content-length")
                            .then(|| v.trim().parse::<usize>().ok())?
                    })
                    .unwrap_or(0);
                if body.len() >= want {
                    return (head.to_string(), body.to_string());
                }
            }
            let n = tcp.read(&mut chunk).await.unwrap();
            assert!(n > 0, "connection closed: {text}");
            buf.extend_from_slice(&chunk[..n]);
        }
    })
    .await;
    let (head, body) = read.expect("no answer before the body was sent");
    let status = head
        .split_whitespace()
        .nth(1)
        .and_then(|c| c.parse().ok())
        .unwrap_or(0);
    (status, body)
}

pub type Ws =
    tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

/// The next text message as JSON (with a timeout).
pub async fn next_reply(ws: &mut Ws) -> Value {
    loop {
        let m = tokio::time::timeout(Duration::from_secs(30), ws.next())
            .await
            .expect("no reply within 30 s")
            .expect("stream ended")
            .unwrap();
        if let Message::Text(t) = m {
            return serde_json::from_str(t.as_str()).unwrap();
        }
    }
}

/// A `trackvla serve` child process on 127.0.0.1:0 (default model, run from
/// a temporary dir so the embedded copy is used), with its stderr collected.
pub struct Child {
    pub process: tokio::process::Child,
    pub addr: String,
    pub log: Arc<std::sync::Mutex<String>>,
}

impl Child {
    pub fn log(&self) -> String {
        self.log.lock().map(|l| l.clone()).unwrap_or_default()
    }
    /// Sends `signal` (e.g. "-TERM") to the process.
    pub fn signal(&self, signal: &str) {
        let pid = self.process.id().expect("running").to_string();
        let ok = std::process::Command::new("kill")
            .args([signal, &pid])
            .status()
            .unwrap();
        assert!(ok.success());
    }
}

/// Starts `trackvla serve ARGS` with `envs` and waits until it listens.
pub async fn spawn_serve(args: &[&str], envs: &[(&str, &str)]) -> Child {
    use tokio::io::{AsyncBufReadExt, BufReader};
    let mut cmd = tokio::process::Command::new(env!("CARGO_BIN_EXE_trackvla"));
    // CPU and f32 whatever the build (a CUDA build would pick the GPU and
    // bf16), unless the test names its own.
    cmd.arg("serve");
    for (flag, value) in [("--device", "cpu"), ("--dtype", "f32")] {
        if !args.contains(&flag) {
            cmd.args([flag, value]);
        }
    }
    cmd.args(args)
        .env("TRACKVLA_ADDR", "127.0.0.1:0")
        .env_remove("TRACKVLA_API_KEY")
        .env("NO_COLOR", "1")
        .env("RUST_LOG", "info")
        .current_dir(std::env::temp_dir())
        .stderr(std::process::Stdio::piped())
        .kill_on_drop(true);
    for (k, v) in envs {
        cmd.env(k, v);
    }
    let mut process = cmd.spawn().unwrap();
    let mut lines = BufReader::new(process.stderr.take().unwrap()).lines();
    let log = Arc::new(std::sync::Mutex::new(String::new()));
    let addr = tokio::time::timeout(Duration::from_secs(60), async {
        while let Some(line) = lines.next_line().await.unwrap() {
            log.lock().unwrap().push_str(&format!("{line}\n"));
            if let Some(rest) = line.split("listening on http://").nth(1) {
                let addr: String = rest
                    .chars()
                    .take_while(|c| c.is_ascii_digit() || *c == '.' || *c == ':')
                    .collect();
                return addr;
            }
        }
        panic!("server exited before listening:\n{}", log.lock().unwrap());
    })
    .await
    .unwrap();
    let sink = log.clone();
    tokio::spawn(async move {
        while let Ok(Some(line)) = lines.next_line().await {
            if let Ok(mut l) = sink.lock() {
                l.push_str(&format!("{line}\n"));
            }
        }
    });
    Child { process, addr, log }
}
