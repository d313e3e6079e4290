//! The robot client and the load generator against the real server
//! started in-process on port 0 with the shipped `weights/tiny` checkpoint
//! (only the plumbing is checked, not the plans). The client runs through
//! `trackvla::client::run_client` with a synthetic camera and a channel sink.

use std::path::Path;
use std::sync::mpsc;
use std::sync::{Arc, Mutex, OnceLock};
use std::time::{Duration, Instant};

use tokio::net::{TcpListener, TcpStream};
use tokio::sync::oneshot;

use trackvla::bench::{make_frames, plot_latency, run_bench, BenchConfig};
use trackvla::client::{
    run_client, ChannelSink, ClientConfig, ClientReport, Command, CommandSink, PatternSource,
    SimRobot,
};
use trackvla::control::{PurePursuitConfig, UnicycleLimits};
use trackvla::model::loader::{load_model, LoadOptions};
use trackvla::model::TrackVla;
use trackvla::server::{run, AppState, ServerConfig};

fn model() -> Arc<TrackVla> {
    static MODEL: OnceLock<Arc<TrackVla>> = OnceLock::new();
    MODEL
        .get_or_init(|| {
            let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("weights/tiny");
            Arc::new(load_model(&dir.display().to_string(), &LoadOptions::default()).unwrap())
        })
        .clone()
}

/// One in-process server at a time: the tests here measure rates and
/// timeouts, and two model workers sharing CI's two cores would starve each
/// other (CI stop 27 saw 9 replies in 2 s with the other server tests of this
/// binary running beside it).
static SERIAL: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

struct Server {
    addr: std::net::SocketAddr,
    state: AppState,
    stop: Option<oneshot::Sender<()>>,
    _serial: tokio::sync::MutexGuard<'static, ()>,
}

impl Server {
    async fn start() -> Self {
        let serial = SERIAL.lock().await;
        let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        let state = AppState::new(model(), ServerConfig::default()).unwrap();
        let (stop, rx) = oneshot::channel::<()>();
        tokio::spawn(run(listener, state.clone(), async move {
            let _ = rx.await;
        }));
        Self {
            addr,
            state,
            stop: Some(stop),
            _serial: serial,
        }
    }
    fn url(&self) -> String {
        format!("http://{}", self.addr)
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        self.state.engine().set_running(true);
        if let Some(s) = self.stop.take() {
            let _ = s.send(());
        }
    }
}

const LIMITS: UnicycleLimits = UnicycleLimits {
    v_max: 0.5,
    v_min: -0.2,
    w_max: 1.0,
    a_max: 1.0,
    alpha_max: 3.0,
};

fn config(server: String) -> ClientConfig {
    ClientConfig {
        server,
        instruction: "follow the man in the red jacket".into(),
        width: 160,
        height: 120,
        fps: 10.0,
        controller: PurePursuitConfig {
            limits: LIMITS,
            ..PurePursuitConfig::default()
        },
        plan_timeout: Duration::from_millis(400),
        reconnect_delay: Duration::from_millis(50),
        max_reconnect_delay: Duration::from_millis(200),
        ..ClientConfig::default()
    }
}

/// A running client: commands arrive on `rx`; `finish` stops it.
struct Running {
    rx: mpsc::Receiver<Command>,
    got: Vec<Command>,
    stop: oneshot::Sender<()>,
    task: tokio::task::JoinHandle<ClientReport>,
}

impl Running {
    fn start(cfg: ClientConfig) -> Self {
        let (tx, rx) = mpsc::channel();
        let (stop, stop_rx) = oneshot::channel::<()>();
        let source = Box::new(PatternSource::new(320, 240, None));
        let task = tokio::spawn(async move {
            run_client(cfg, source, Box::new(ChannelSink(tx)), async move {
                let _ = stop_rx.await;
            })
            .await
            .unwrap()
        });
        Self {
            rx,
            got: Vec::new(),
            stop,
            task,
        }
    }
    fn drain(&mut self) -> &[Command] {
        self.got.extend(self.rx.try_iter());
        &self.got
    }
    /// Waits until a fresh command follows a plan satisfying `pred`.
    async fn wait_for(&mut self, what: &str, pred: impl Fn(u64) -> bool) -> Command {
        let deadline = Instant::now() + Duration::from_secs(20);
        loop {
            let from = self.got.len();
            self.drain();
            if let Some(c) = self.got[from..]
                .iter()
                .find(|c| !c.stop && c.plan_frame.is_some_and(&pred))
            {
                return *c;
            }
            assert!(Instant::now() < deadline, "timed out waiting for {what}");
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    }
    async fn finish(self) -> (Vec<Command>, ClientReport) {
        let Running {
            rx,
            mut got,
            stop,
            task,
        } = self;
        let _ = stop.send(());
        let report = task.await.unwrap();
        got.extend(rx.try_iter());
        (got, report)
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn fifty_hz_within_limits_and_stops_when_the_server_goes_quiet() {
    let s = Server::start().await;
    let mut c = Running::start(config(s.url()));
    c.wait_for("a first plan", |_| true).await;
    tokio::time::sleep(Duration::from_millis(2000)).await;
    // The server stops answering: the model worker is held.
    s.state.engine().set_running(false);
    let t_quiet = c.drain().last().unwrap().t;
    tokio::time::sleep(Duration::from_millis(1500)).await;
    let (cmds, report) = c.finish().await;
    s.state.engine().set_running(true);

    // ~50 Hz over the first 2 s of following.
    let window: Vec<&Command> = cmds
        .iter()
        .filter(|c| c.t > t_quiet - 2.0 && c.t <= t_quiet)
        .collect();
    let hz = window.len() as f64 / 2.0;
    assert!((40.0..=55.0).contains(&hz), "{hz} Hz");
    // Sequence numbers are consecutive, time increases.
    for w in cmds.windows(2) {
        assert_eq!(w[1].seq, w[0].seq + 1);
        assert!(w[1].t >= w[0].t);
    }
    // Velocity and acceleration limits.
    for c in &cmds {
        assert!(
            c.v <= LIMITS.v_max + 1e-6 && c.v >= LIMITS.v_min - 1e-6,
            "{c:?}"
        );
        assert!(c.w.abs() <= LIMITS.w_max + 1e-6, "{c:?}");
    }
    for w in cmds.windows(2) {
        if !w[0].stop && !w[1].stop {
            assert!((w[1].v - w[0].v).abs() <= LIMITS.a_max * w[1].dt + 1e-4);
            assert!((w[1].w - w[0].w).abs() <= LIMITS.alpha_max * w[1].dt + 1e-4);
        }
    }
    assert!(cmds.iter().any(|c| !c.stop && (c.v != 0.0 || c.w != 0.0)));
    // The reply in flight at the hold may still land; after it + the
    // timeout, the robot stands still.
    let late: Vec<&Command> = cmds.iter().filter(|c| c.t > t_quiet + 1.0).collect();
    assert!(late.len() > 15, "{}", late.len());
    for c in late {
        assert!(c.stop && c.v == 0.0 && c.w == 0.0, "{c:?}");
    }
    assert!(cmds.last().unwrap().stop);
    assert_eq!(report.sessions.len(), 1);
    // The client kept replanning while following: several replies, however
    // slow the shared machine (the rate is the bench's job, not this test's).
    assert!(report.replies >= 4, "{report:?}");
}

/// A TCP forwarder whose connections can be cut, as a flaky link would.
struct Proxy {
    addr: std::net::SocketAddr,
    conns: Arc<Mutex<Vec<tokio::task::AbortHandle>>>,
}

impl Proxy {
    async fn start(to: std::net::SocketAddr) -> Self {
        let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        let conns = Arc::new(Mutex::new(Vec::new()));
        let c2 = conns.clone();
        tokio::spawn(async move {
            while let Ok((mut a, _)) = listener.accept().await {
                let h = tokio::spawn(async move {
                    if let Ok(mut b) = TcpStream::connect(to).await {
                        let _ = tokio::io::copy_bidirectional(&mut a, &mut b).await;
                    }
                });
                c2.lock().unwrap().push(h.abort_handle());
            }
        });
        Self { addr, conns }
    }
    fn cut(&self) {
        for h in self.conns.lock().unwrap().drain(..) {
            h.abort();
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn reconnects_to_the_same_session_and_makes_a_new_one_after_404() {
    let s = Server::start().await;
    let proxy = Proxy::start(s.addr).await;
    let url = format!("http://{}", proxy.addr);
    let http = reqwest::Client::new();
    let sid = trackvla::client::create_session(&http, &url, None, "follow the person", None)
        .await
        .unwrap();
    let mut c = Running::start(ClientConfig {
        session: Some(sid.clone()),
        ..config(url)
    });
    let first = c.wait_for("replies", |i| i >= 3).await;
    let before = first.plan_frame.unwrap();
    proxy.cut();
    // Same session: its frame indices go on from where they were.
    c.wait_for("replies after the reconnect", |i| i > before + 3)
        .await;
    assert_eq!(s.state.sessions().len(), 1);
    // The server forgets the session: the client makes a new one, whose
    // frame indices start again from 0.
    let r = http
        .delete(format!("{}/v1/sessions/{sid}", s.url()))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 204);
    c.wait_for("a plan from the new session", |i| i < 3).await;
    let (_, report) = c.finish().await;
    assert_eq!(report.sessions.len(), 2, "{report:?}");
    assert_eq!(report.sessions[0], sid);
    assert_ne!(report.sessions[1], sid);
    assert!(report.connections >= 3, "{report:?}");
}

#[test]
fn sim_actuator_moves_the_simulated_robot() {
    let robot = SimRobot::new(trackvla::sim::Task::Stt, 3);
    let (p0, _) = robot.robot_and_target();
    let mut act = robot.actuator();
    for seq in 0..50 {
        act.send(&Command {
            seq,
            t: seq as f64 * 0.02,
            v: 0.0,
            w: 1.0,
            dt: 0.02,
            stop: false,
            plan_frame: None,
        })
        .unwrap();
    }
    let (p1, _) = robot.robot_and_target();
    let turned = trackvla::control::wrap_angle(p1.yaw - p0.yaw);
    assert!((turned - 1.0).abs() < 1e-3, "{turned}");
    // The camera renders from the new pose.
    use trackvla::client::FrameSource;
    let img = robot.camera().capture().unwrap().unwrap();
    assert_eq!(img.dimensions(), (640, 480));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bench_two_sessions_two_seconds() {
    let s = Server::start().await;
    let frames = make_frames(4, 320, 240, 80, false).unwrap();
    let rep = run_bench(BenchConfig {
        server: s.url(),
        api_key: None,
        sessions: 2,
        fps: 5.0,
        duration: Duration::from_secs(2),
        instruction: "follow the person".into(),
        frames,
        drain: Duration::from_secs(5),
    })
    .await
    .unwrap();
    assert_eq!(rep.per_session.len(), 2);
    assert_eq!(rep.errors, 0, "{rep:?}");
    for p in &rep.per_session {
        assert!(p.frames_sent >= 9, "{p:?}");
        assert_eq!(p.replies + p.dropped_frames + p.unanswered, p.frames_sent);
        assert!(p.latency_ms.p50 > 0.0 && p.latency_ms.p50 <= p.latency_ms.max);
    }
    // Replies per second over both sessions (10 frames/s offered): well
    // above zero however slow the shared machine; the figure itself is the
    // bench subcommand's to report.
    assert!(rep.throughput_fps > 1.0, "{rep:?}");
    let json = serde_json::to_value(&rep).unwrap();
    assert!(json["latency_ms"]["p99"].as_f64().unwrap() > 0.0);
    let img = plot_latency(&rep);
    assert!(img.width() > 100);
}
