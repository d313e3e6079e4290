//! The fleet harness: what a deployment puts around `trackvla serve`
//! replicas, run for real on 127.0.0.1 inside temporary folders, without
//! root: a private redis-server ([`Redis`]), the shipped `deploy/nginx.conf`
//! in front of replicas ([`Nginx`]), HTTPS requests through curl ([`curl`],
//! [`Nginx::https`]), replicas with fleet flags ([`spawn_replica`],
//! [`spawn_replicas`], [`spawn_replica_at`]), a hard kill
//! ([`Child::sigkill`]) and a fake replica that hangs up on every request
//! ([`HangUp`]).
//!
//! redis-server, nginx, openssl and curl must be installed (`.ci/run`
//! installs them); a missing one fails the test with the package to install,
//! it never skips it.

use std::io::{BufRead, BufReader, Read, Write};
use std::net::{TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use serde_json::Value;

use super::{root, spawn_serve, Child};

/// A port free on 127.0.0.1 now (bound to port 0, then released).
pub fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .expect("binding 127.0.0.1:0")
        .port()
}

/// Where `program` is: on `PATH`, else in the sbin folders an ordinary
/// user's `PATH` often lacks (Debian installs nginx in /usr/sbin). Fails
/// with the package to install when it is nowhere.
pub fn program(name: &str, package: &str) -> PathBuf {
    let path = std::env::var_os("PATH").unwrap_or_default();
    let dirs = std::env::split_paths(&path)
        .chain(["/usr/sbin", "/sbin", "/usr/local/sbin"].map(PathBuf::from));
    for dir in dirs {
        let p = dir.join(name);
        if p.is_file() {
            return p;
        }
    }
    panic!(
        "`{name}` is not installed: the fleet tests need the `{package}` package \
         (`apt-get install {package}`; .ci/run installs it)"
    )
}

/// Waits until `addr` accepts TCP connections, or panics after `limit`
/// (sooner if `alive` says the process has exited).
fn wait_listening(addr: &str, limit: Duration, mut alive: impl FnMut() -> Result<(), String>) {
    let start = Instant::now();
    loop {
        if TcpStream::connect(addr).is_ok() {
            return;
        }
        if let Err(why) = alive() {
            panic!("nothing listens on {addr}: {why}");
        }
        assert!(
            start.elapsed() < limit,
            "nothing listens on {addr} after {limit:?}"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Sends `signal` to process `pid` (a negative pid: its process group).
fn send_signal(pid: i32, signal: libc::c_int) {
    // SAFETY: kill(2) has no memory-safety preconditions.
    unsafe {
        libc::kill(pid, signal);
    }
}

// ---- redis ------------------------------------------------------------------------------

/// A private redis-server on a free 127.0.0.1 port, without persistence
/// (`--save '' --appendonly no`), its folder a temporary one. Killed on drop.
pub struct Redis {
    process: Option<std::process::Child>,
    port: u16,
    dir: tempfile::TempDir,
    /// `--requirepass`, when set.
    password: Option<String>,
}

/// A redis reply.
#[derive(Debug, Clone, PartialEq)]
pub enum Resp {
    Simple(String),
    Error(String),
    Int(i64),
    Bulk(Option<Vec<u8>>),
    Array(Option<Vec<Resp>>),
}

impl Resp {
    /// The reply as text (simple string, error, integer or bulk string).
    pub fn text(&self) -> Option<String> {
        match self {
            Resp::Simple(s) | Resp::Error(s) => Some(s.clone()),
            Resp::Int(i) => Some(i.to_string()),
            Resp::Bulk(Some(b)) => Some(String::from_utf8_lossy(b).into_owned()),
            _ => None,
        }
    }
}

impl Redis {
    /// Starts redis-server on a free port and waits until it answers PING.
    pub fn start() -> Redis {
        Self::start_with(None)
    }

    /// One that wants `AUTH password` (its [`Redis::url`] carries it).
    pub fn with_password(password: &str) -> Redis {
        Self::start_with(Some(password.to_string()))
    }

    fn start_with(password: Option<String>) -> Redis {
        let dir = tempfile::tempdir().expect("temporary folder");
        let mut redis = Redis {
            process: None,
            port: free_port(),
            dir,
            password,
        };
        redis.start_again();
        redis
    }

    /// `redis://127.0.0.1:PORT/`, for `--session-store`.
    pub fn url(&self) -> String {
        match &self.password {
            Some(p) => format!("redis://:{p}@127.0.0.1:{}/", self.port),
            None => format!("redis://127.0.0.1:{}/", self.port),
        }
    }

    pub fn port(&self) -> u16 {
        self.port
    }

    /// `127.0.0.1:PORT`.
    pub fn addr(&self) -> String {
        format!("127.0.0.1:{}", self.port)
    }

    /// Stops the server with SIGTERM and waits for it to exit. Without
    /// persistence every key is gone: a later [`Redis::start_again`] is a
    /// store that restarted empty.
    pub fn stop(&mut self) {
        if let Some(mut p) = self.process.take() {
            send_signal(p.id() as i32, libc::SIGTERM);
            let _ = p.wait();
        }
    }

    /// Starts the server (again) on the same port and waits until it answers
    /// PING; a server already running is stopped first.
    pub fn start_again(&mut self) {
        self.stop();
        let mut cmd = Command::new(program("redis-server", "redis-server"));
        if let Some(p) = &self.password {
            cmd.args(["--requirepass", p]);
        }
        let process = cmd
            .args(["--port", &self.port.to_string()])
            .args(["--bind", "127.0.0.1"])
            .args(["--save", ""])
            .args(["--appendonly", "no"])
            .arg("--dir")
            .arg(self.dir.path())
            .arg("--logfile")
            .arg(self.dir.path().join("redis.log"))
            .args(["--daemonize", "no"])
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap_or_else(|e| panic!("starting redis-server: {e}"));
        self.process = Some(process);
        let start = Instant::now();
        loop {
            if self.ping() {
                return;
            }
            if let Some(Ok(Some(status))) = self.process.as_mut().map(|p| p.try_wait()) {
                panic!("redis-server exited ({status}):\n{}", self.log());
            }
            assert!(
                start.elapsed() < Duration::from_secs(10),
                "redis-server on port {} does not answer PING after 10 s:\n{}",
                self.port,
                self.log()
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// True when the server answers `PING\r\n` with `+PONG` within 1 s.
    pub fn ping(&self) -> bool {
        let Ok(mut tcp) = TcpStream::connect(self.addr()) else {
            return false;
        };
        let _ = tcp.set_read_timeout(Some(Duration::from_secs(1)));
        let (ask, want): (Vec<u8>, &[u8]) = match &self.password {
            Some(p) => (
                format!("AUTH {p}\r\nPING\r\n").into_bytes(),
                b"+OK\r\n+PONG\r\n",
            ),
            None => (b"PING\r\n".to_vec(), b"+PONG\r\n"),
        };
        if tcp.write_all(&ask).is_err() {
            return false;
        }
        let mut buf = vec![0u8; want.len()];
        tcp.read_exact(&mut buf).is_ok() && buf == want
    }

    /// Pauses the server (SIGSTOP): connections stay open and nothing is
    /// answered, as when a store hangs. [`Redis::thaw`] resumes it.
    pub fn freeze(&self) {
        if let Some(p) = &self.process {
            send_signal(p.id() as i32, libc::SIGSTOP);
        }
    }

    /// Resumes a server paused by [`Redis::freeze`].
    pub fn thaw(&self) {
        if let Some(p) = &self.process {
            send_signal(p.id() as i32, libc::SIGCONT);
        }
    }

    /// Runs one command (e.g. `["DBSIZE"]`, `["KEYS", "*"]`) and returns its
    /// reply; panics if the server does not answer within 5 s.
    pub fn command(&self, args: &[&str]) -> Resp {
        let mut tcp = TcpStream::connect(self.addr()).expect("connecting to redis");
        tcp.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
        let mut req = format!("*{}\r\n", args.len()).into_bytes();
        for a in args {
            req.extend_from_slice(format!("${}\r\n", a.len()).as_bytes());
            req.extend_from_slice(a.as_bytes());
            req.extend_from_slice(b"\r\n");
        }
        tcp.write_all(&req).expect("writing to redis");
        read_resp(&mut BufReader::new(tcp))
    }

    /// The server's log.
    pub fn log(&self) -> String {
        std::fs::read_to_string(self.dir.path().join("redis.log")).unwrap_or_default()
    }
}

fn read_resp(r: &mut impl BufRead) -> Resp {
    let mut line = String::new();
    r.read_line(&mut line).expect("reading a redis reply");
    let line = line.trim_end_matches("\r\n");
    let (kind, rest) = line.split_at(1.min(line.len()));
    let num = || rest.parse::<i64>().expect("a redis length");
    match kind {
        "+" => Resp::Simple(rest.to_string()),
        "-" => Resp::Error(rest.to_string()),
        ":" => Resp::Int(num()),
        "$" if num() < 0 => Resp::Bulk(None),
        "$" => {
            let mut b = vec![0u8; num() as usize + 2];
            r.read_exact(&mut b).expect("reading a bulk string");
            b.truncate(b.len() - 2);
            Resp::Bulk(Some(b))
        }
        "*" if num() < 0 => Resp::Array(None),
        "*" => Resp::Array(Some((0..num()).map(|_| read_resp(r)).collect())),
        _ => panic!("not a redis reply: {line:?}"),
    }
}

impl Drop for Redis {
    fn drop(&mut self) {
        if let Some(mut p) = self.process.take() {
            let _ = p.kill();
            let _ = p.wait();
        }
    }
}

// ---- nginx ------------------------------------------------------------------------------

/// The shipped `deploy/nginx.conf`.
pub fn shipped_nginx_conf() -> PathBuf {
    root().join("deploy/nginx.conf")
}

/// Where [`render_nginx_conf`] puts an instance.
pub struct NginxSite<'a> {
    /// `host:port` of every replica.
    pub replicas: &'a [String],
    pub http_port: u16,
    pub https_port: u16,
    pub cert: &'a Path,
    pub key: &'a Path,
    /// Access log and temporary folders go here.
    pub dir: &'a Path,
}

/// The shipped config with its marked lines (`… # @NAME`) substituted:
/// `@REPLICA` lines (the first one's parameters repeated for every replica,
/// the others dropped), `@HTTP_LISTEN` / `@HTTPS_LISTEN` on 127.0.0.1 and the
/// given ports, `@CERT` / `@CERT_KEY`, `@ACCESS_LOG` and each `@TEMP` folder
/// into `site.dir`. Every marker must be present, so the file and the
/// harness cannot drift apart silently.
pub fn render_nginx_conf(shipped: &str, site: &NginxSite) -> String {
    assert!(!site.replicas.is_empty(), "an upstream needs a replica");
    let mut out = String::new();
    let mut seen: Vec<String> = Vec::new();
    for line in shipped.lines() {
        // A directive with a trailing marker; comment lines stay as they are.
        let marked = line
            .split_once("# @")
            .filter(|(d, _)| !d.trim().is_empty() && !d.trim_start().starts_with('#'));
        let Some((directive, marker)) = marked else {
            out.push_str(line);
            out.push('\n');
            continue;
        };
        let marker = marker.trim();
        let indent = &directive[..directive.len() - directive.trim_start().len()];
        let words: Vec<&str> = directive
            .trim()
            .trim_end_matches(';')
            .split_whitespace()
            .collect();
        assert!(words.len() >= 2, "marked line without an argument: {line}");
        let with_arg = |arg: &str| {
            let mut w = words.clone();
            w[1] = arg;
            format!("{indent}{};\n", w.join(" "))
        };
        match marker {
            "REPLICA" => {
                if !seen.iter().any(|m| m == "REPLICA") {
                    for r in site.replicas {
                        out.push_str(&with_arg(r));
                    }
                }
            }
            "HTTP_LISTEN" => out.push_str(&with_arg(&format!("127.0.0.1:{}", site.http_port))),
            "HTTPS_LISTEN" => out.push_str(&with_arg(&format!("127.0.0.1:{}", site.https_port))),
            "CERT" => out.push_str(&with_arg(&site.cert.display().to_string())),
            "CERT_KEY" => out.push_str(&with_arg(&site.key.display().to_string())),
            "ACCESS_LOG" => out.push_str(&with_arg(
                &site.dir.join("access.log").display().to_string(),
            )),
            "TEMP" => {
                let name = Path::new(words[1])
                    .file_name()
                    .unwrap_or_else(|| panic!("a temporary folder without a name: {line}"));
                let path = site.dir.join("temp").join(name);
                out.push_str(&with_arg(&path.display().to_string()));
            }
            other => panic!("unknown marker @{other} in deploy/nginx.conf: {line}"),
        }
        seen.push(marker.to_string());
    }
    for m in [
        "REPLICA",
        "HTTP_LISTEN",
        "HTTPS_LISTEN",
        "CERT",
        "CERT_KEY",
        "ACCESS_LOG",
        "TEMP",
    ] {
        assert!(
            seen.iter().any(|s| s == m),
            "deploy/nginx.conf has no line marked # @{m}"
        );
    }
    out
}

/// Makes a self-signed certificate for `localhost` and 127.0.0.1, valid one
/// day, as `dir/cert.pem` and `dir/key.pem`.
pub fn make_certificate(dir: &Path) -> (PathBuf, PathBuf) {
    let (cert, key) = (dir.join("cert.pem"), dir.join("key.pem"));
    let out = Command::new(program("openssl", "openssl"))
        .args(["req", "-x509", "-newkey", "rsa:2048", "-nodes"])
        .args(["-subj", "/CN=localhost"])
        .args(["-addext", "subjectAltName=DNS:localhost,IP:127.0.0.1"])
        .args(["-days", "1"])
        .arg("-keyout")
        .arg(&key)
        .arg("-out")
        .arg(&cert)
        .output()
        .expect("running openssl");
    assert!(
        out.status.success(),
        "openssl req failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    (cert, key)
}

/// nginx on the shipped config, in the foreground under a temporary prefix,
/// on free 127.0.0.1 ports with a self-signed certificate. Its process group
/// is killed on drop.
pub struct Nginx {
    process: std::process::Child,
    dir: tempfile::TempDir,
    pub http_port: u16,
    pub https_port: u16,
    pub replicas: Vec<String>,
}

/// The result of `nginx -t` on a rendered config.
pub struct NginxCheck {
    pub ok: bool,
    pub output: String,
}

/// A temporary folder holding a rendered config and its certificate.
struct Prepared {
    dir: tempfile::TempDir,
    conf: PathBuf,
    http_port: u16,
    https_port: u16,
}

fn prepare(replicas: &[String]) -> Prepared {
    let dir = tempfile::tempdir().expect("temporary folder");
    // nginx's worker processes may run as another user when the tests run
    // as root: let them into the folder (the key stays 0600, read by the
    // master).
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(dir.path(), std::fs::Permissions::from_mode(0o755)).unwrap();
    std::fs::create_dir_all(dir.path().join("temp")).unwrap();
    let (cert, key) = make_certificate(dir.path());
    let shipped = std::fs::read_to_string(shipped_nginx_conf()).expect("reading deploy/nginx.conf");
    let (http_port, https_port) = (free_port(), free_port());
    let conf = render_nginx_conf(
        &shipped,
        &NginxSite {
            replicas,
            http_port,
            https_port,
            cert: &cert,
            key: &key,
            dir: dir.path(),
        },
    );
    let conf_path = dir.path().join("nginx.conf");
    std::fs::write(&conf_path, conf).unwrap();
    Prepared {
        dir,
        conf: conf_path,
        http_port,
        https_port,
    }
}

fn nginx_command(p: &Prepared) -> Command {
    let d = p.dir.path();
    let mut cmd = Command::new(program("nginx", "nginx"));
    cmd.arg("-p")
        .arg(format!("{}/", d.display()))
        .arg("-c")
        .arg(&p.conf)
        .arg("-e")
        .arg(d.join("error.log"))
        .arg("-g")
        .arg(format!(
            "daemon off; pid {};",
            d.join("nginx.pid").display()
        ));
    cmd
}

/// Runs `nginx -t` on the shipped config rendered for `replicas`.
pub fn nginx_check(replicas: &[String]) -> NginxCheck {
    let p = prepare(replicas);
    let out = nginx_command(&p)
        .arg("-t")
        .output()
        .expect("running nginx -t");
    NginxCheck {
        ok: out.status.success(),
        output: format!(
            "{}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        ),
    }
}

impl Nginx {
    /// Starts nginx in front of `replicas` (`host:port` each) and waits
    /// until both listeners accept connections.
    pub fn start(replicas: &[String]) -> Nginx {
        use std::os::unix::process::CommandExt;
        let p = prepare(replicas);
        let process = nginx_command(&p)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .process_group(0)
            .spawn()
            .expect("starting nginx");
        let mut nginx = Nginx {
            process,
            dir: p.dir,
            http_port: p.http_port,
            https_port: p.https_port,
            replicas: replicas.to_vec(),
        };
        for port in [nginx.http_port, nginx.https_port] {
            let addr = format!("127.0.0.1:{port}");
            wait_listening(&addr, Duration::from_secs(10), || {
                match nginx.process.try_wait() {
                    Ok(Some(status)) => Err(format!(
                        "nginx exited ({status}):\n{}",
                        std::fs::read_to_string(nginx.dir.path().join("error.log"))
                            .unwrap_or_default()
                    )),
                    _ => Ok(()),
                }
            });
        }
        nginx
    }

    /// `http://127.0.0.1:PORT`
    pub fn http_base(&self) -> String {
        format!("http://127.0.0.1:{}", self.http_port)
    }

    /// `ws://127.0.0.1:PORT`
    pub fn ws_base(&self) -> String {
        format!("ws://127.0.0.1:{}", self.http_port)
    }

    /// `https://127.0.0.1:PORT` (the certificate names 127.0.0.1 and localhost).
    pub fn https_base(&self) -> String {
        format!("https://127.0.0.1:{}", self.https_port)
    }

    /// The self-signed certificate, to trust as the CA (`curl --cacert`).
    pub fn ca_cert_path(&self) -> PathBuf {
        self.dir.path().join("cert.pem")
    }

    /// The rendered config nginx runs.
    pub fn conf_path(&self) -> PathBuf {
        self.dir.path().join("nginx.conf")
    }

    pub fn error_log(&self) -> String {
        std::fs::read_to_string(self.dir.path().join("error.log")).unwrap_or_default()
    }

    /// Every access-log line so far, parsed (one JSON object per request:
    /// `method`, `uri`, `status`, `session`, `upstream`, `upstream_status`,
    /// times; see `log_format trackvla`).
    pub fn access_log(&self) -> Vec<Value> {
        std::fs::read_to_string(self.dir.path().join("access.log"))
            .unwrap_or_default()
            .lines()
            .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{e}: {l}")))
            .collect()
    }

    /// The access log once `done` holds for it (nginx writes a line after the
    /// response has gone out, so it may lag the client by a moment); panics
    /// after 5 s with the log.
    pub fn access_log_when(&self, done: impl Fn(&[Value]) -> bool) -> Vec<Value> {
        let start = Instant::now();
        loop {
            let log = self.access_log();
            if done(&log) {
                return log;
            }
            assert!(
                start.elapsed() < Duration::from_secs(5),
                "the access log never got there:\n{}",
                log.iter().map(|v| format!("{v}\n")).collect::<String>()
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// An HTTPS request through curl, trusting [`Nginx::ca_cert_path`];
    /// `body` is (content type, bytes). Panics if curl fails.
    pub async fn https(
        &self,
        method: &str,
        path: &str,
        body: Option<(&str, Vec<u8>)>,
    ) -> CurlReply {
        let ca = self.ca_cert_path().display().to_string();
        let url = format!("{}{path}", self.https_base());
        let mut args = vec!["--cacert", &ca, "-X", method];
        let content_type;
        let stdin = match body {
            Some((ct, bytes)) => {
                content_type = format!("Content-Type: {ct}");
                args.extend(["-H", &content_type, "--data-binary", "@-"]);
                Some(bytes)
            }
            None => None,
        };
        args.push(&url);
        curl(&args, stdin)
            .await
            .unwrap_or_else(|e| panic!("curl {method} {url}: {e}"))
    }
}

impl Drop for Nginx {
    fn drop(&mut self) {
        // The master and its workers: a killed master alone would leave
        // workers holding the ports.
        send_signal(-(self.process.id() as i32), libc::SIGKILL);
        let _ = self.process.wait();
    }
}

// ---- curl -------------------------------------------------------------------------------

/// A response as curl received it.
#[derive(Debug)]
pub struct CurlReply {
    pub status: u16,
    /// Header names in lower case, in order.
    pub headers: Vec<(String, String)>,
    pub body: Vec<u8>,
}

impl CurlReply {
    pub fn header(&self, name: &str) -> Option<&str> {
        let name = name.to_ascii_lowercase();
        self.headers
            .iter()
            .find(|(k, _)| *k == name)
            .map(|(_, v)| v.as_str())
    }
    pub fn text(&self) -> String {
        String::from_utf8_lossy(&self.body).into_owned()
    }
    pub fn json(&self) -> Value {
        serde_json::from_slice(&self.body)
            .unwrap_or_else(|e| panic!("{e}: {} {}", self.status, self.text()))
    }
}

/// Runs `curl -sS ARGS` (within 20 s, no `Expect: 100-continue`), with
/// `stdin` as its input (for `--data-binary @-`). `Err` has curl's exit
/// status and message: e.g. 60 for a certificate that is not trusted.
pub async fn curl(args: &[&str], stdin: Option<Vec<u8>>) -> Result<CurlReply, String> {
    let curl = program("curl", "curl");
    let dir = tempfile::tempdir().expect("temporary folder");
    let (head, body) = (dir.path().join("head"), dir.path().join("body"));
    let mut cmd = tokio::process::Command::new(curl);
    cmd.args(["-sS", "--max-time", "20", "-H", "Expect:"])
        .arg("-D")
        .arg(&head)
        .arg("-o")
        .arg(&body)
        .args(args)
        .stdin(if stdin.is_some() {
            Stdio::piped()
        } else {
            Stdio::null()
        })
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .kill_on_drop(true);
    let mut child = cmd.spawn().expect("running curl");
    if let Some(bytes) = stdin {
        use tokio::io::AsyncWriteExt;
        let mut input = child.stdin.take().unwrap();
        input.write_all(&bytes).await.expect("writing curl's input");
    }
    let out = child.wait_with_output().await.expect("waiting for curl");
    if !out.status.success() {
        return Err(format!(
            "curl exited with {}: {}",
            out.status.code().unwrap_or(-1),
            String::from_utf8_lossy(&out.stderr).trim()
        ));
    }
    let head = std::fs::read_to_string(&head).unwrap_or_default();
    // The last header block (after any interim 1xx response).
    let block = head
        .split("\r\n\r\n")
        .filter(|b| !b.trim().is_empty())
        .last()
        .unwrap_or_default();
    let mut lines = block.lines();
    let status = lines
        .next()
        .and_then(|l| l.split_whitespace().nth(1))
        .and_then(|c| c.parse().ok())
        .unwrap_or_else(|| panic!("no status line in curl's headers: {head:?}"));
    let headers = lines
        .filter_map(|l| l.split_once(':'))
        .map(|(k, v)| (k.trim().to_ascii_lowercase(), v.trim().to_string()))
        .collect();
    Ok(CurlReply {
        status,
        headers,
        body: std::fs::read(&body).unwrap_or_default(),
    })
}

// ---- replicas ---------------------------------------------------------------------------

/// Flags every fleet replica gets: behind the proxy every robot shares the
/// proxy's address, so the per-address session limit is the proxy's job
/// (`limit_req` in deploy/nginx.conf).
pub const REPLICA_FLAGS: [&str; 2] = ["--session-rate-per-min", "0"];

/// Starts a replica (`trackvla serve` + [`REPLICA_FLAGS`] + `args`) on a
/// free port and waits until it listens; `child.addr` is its `host:port`.
pub async fn spawn_replica(args: &[&str], envs: &[(&str, &str)]) -> Child {
    let all: Vec<&str> = REPLICA_FLAGS.iter().chain(args).copied().collect();
    spawn_serve(&all, envs).await
}

/// Starts `n` replicas together ([`spawn_replica`] with the same `args` and
/// `envs`); `addrs` of the result is what [`Nginx::start`] takes.
pub async fn spawn_replicas(n: usize, args: &[&str], envs: &[(&str, &str)]) -> Vec<Child> {
    futures_util::future::join_all((0..n).map(|_| spawn_replica(args, envs))).await
}

/// The `host:port` of each replica.
pub fn addrs(replicas: &[Child]) -> Vec<String> {
    replicas.iter().map(|r| r.addr.clone()).collect()
}

/// Starts a replica on `addr` (e.g. where a killed one listened, so that the
/// proxy's list still names it).
pub async fn spawn_replica_at(addr: &str, args: &[&str], envs: &[(&str, &str)]) -> Child {
    let all: Vec<&str> = ["--addr", addr]
        .iter()
        .chain(&REPLICA_FLAGS)
        .chain(args)
        .copied()
        .collect();
    spawn_serve(&all, envs).await
}

impl Child {
    /// SIGKILL (no drain, as a crash or an OOM kill), then waits until the
    /// process is gone.
    pub async fn sigkill(&mut self) {
        let _ = self.process.start_kill();
        let _ = self.process.wait().await;
    }
}

// ---- a replica that hangs up ------------------------------------------------------------

/// A fake replica on 127.0.0.1: it reads each request's headers, counts the
/// request and closes the connection without answering (a replica that
/// crashed with the request in hand). Stops on drop.
pub struct HangUp {
    pub addr: String,
    requests: Arc<AtomicUsize>,
    task: tokio::task::JoinHandle<()>,
}

impl HangUp {
    pub async fn start() -> HangUp {
        use tokio::io::AsyncReadExt;
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap().to_string();
        let requests = Arc::new(AtomicUsize::new(0));
        let count = requests.clone();
        let task = tokio::spawn(async move {
            while let Ok((mut tcp, _)) = listener.accept().await {
                let count = count.clone();
                tokio::spawn(async move {
                    let mut buf = Vec::new();
                    let mut chunk = [0u8; 4096];
                    while !buf.windows(4).any(|w| w == b"\r\n\r\n") {
                        match tcp.read(&mut chunk).await {
                            Ok(0) | Err(_) => return,
                            Ok(n) => buf.extend_from_slice(&chunk[..n]),
                        }
                    }
                    count.fetch_add(1, Ordering::SeqCst);
                });
            }
        });
        HangUp {
            addr,
            requests,
            task,
        }
    }

    /// Requests whose headers arrived.
    pub fn requests(&self) -> usize {
        self.requests.load(Ordering::SeqCst)
    }
}

impl Drop for HangUp {
    fn drop(&mut self) {
        self.task.abort();
    }
}
