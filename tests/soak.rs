//! `trackvla bench --soak` in short against an in-process server: good
//! robots and every attack kind at once, then an overload phase. A server
//! whose limits hold passes; one with a limit switched off fails the verdict.

use std::time::Duration;

use trackvla::bench::soak::{format_soak_report, run_soak, SoakConfig, SoakReport};
use trackvla::bench::{make_frames, BenchConfig};
use trackvla::server::ServerConfig;

mod harness;
use harness::*;

fn soak_config(s: &Server, sessions: usize, secs: f64, hostile_per_sec: f64) -> SoakConfig {
    SoakConfig {
        good: BenchConfig {
            server: s.base.clone(),
            api_key: None,
            sessions,
            fps: 3.0,
            duration: Duration::from_secs_f64(secs),
            instruction: INSTRUCTION.into(),
            frames: make_frames(4, 96, 72, 80, true).unwrap(),
            drain: Duration::from_secs(5),
        },
        hostile_per_sec,
        header_timeout: Duration::from_millis(500),
        // The server runs in this process.
        server_pid: Some(std::process::id()),
        overload: None,
        flood_max: 50_000,
        max_half_open: 3,
        skip: Vec::new(),
        progress_every: Duration::from_secs(2),
    }
}

/// Short timeouts; the default limits otherwise.
fn strict() -> ServerConfig {
    ServerConfig {
        header_timeout: Duration::from_millis(500),
        body_timeout: Duration::from_millis(500),
        ..Default::default()
    }
}

fn kind<'a>(r: &'a SoakReport, name: &str) -> &'a trackvla::bench::hostile::AttackStats {
    r.hostile
        .per_kind
        .iter()
        .find(|k| k.kind == name)
        .unwrap_or_else(|| panic!("no {name} attack sent:\n{}", format_soak_report(r)))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_short_soak_with_every_attack_passes() {
    let s = Server::start(strict()).await;
    let mut cfg = soak_config(&s, 2, 5.0, 5.0);
    cfg.overload = Some((4, 10.0, Duration::from_secs(2)));
    let r = run_soak(cfg).await.unwrap();
    let text = format_soak_report(&r);
    assert!(r.passed, "{text}");
    assert_eq!(r.good.errors, 0, "{text}");
    assert_eq!(r.hostile.unexpected, 0, "{text}");
    assert!(r.good.answered >= 10, "{text}");
    // 25 attack ticks over 12 kinds (a stalled machine may skip a few ticks):
    // nearly every kind at least once.
    assert!(r.hostile.per_kind.len() >= 10, "{text}");
    assert!(r.hostile.sent >= 15, "{text}");
    assert!(kind(&r, "ws_flood").expected >= 1, "{text}");
    assert!(kind(&r, "half_sent_headers").expected >= 1, "{text}");
    let rss = r.rss.as_ref().expect("RSS sampled");
    assert!(rss.samples >= 3 && rss.first_window_max_mib > 0.0, "{text}");
    let o = r.overload.as_ref().expect("overload phase");
    assert_eq!(o.traffic.sessions, 4);
    assert!(o.traffic.answered > 0, "{text}");
    assert_eq!(o.traffic.errors, 0, "{text}");
    let json = serde_json::to_value(&r).unwrap();
    assert_eq!(json["passed"], true);
    assert!(json["hostile"]["per_kind"][0]["expected_answer"].is_string());
    // Nothing left behind: the robots' and the mix's sessions are deleted.
    assert_eq!(s.state.sessions().len(), 0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_limit_switched_off_fails_the_soak() {
    let s = Server::start(ServerConfig {
        allowed_origins: vec!["*".into()],
        ..strict()
    })
    .await;
    let r = run_soak(soak_config(&s, 1, 2.5, 6.0)).await.unwrap();
    let text = format_soak_report(&r);
    assert!(!r.passed, "{text}");
    assert_eq!(r.good.errors, 0, "{text}");
    let origin = kind(&r, "foreign_origin");
    assert!(origin.unexpected >= 1, "{text}");
    let example = origin.example_unexpected.as_deref().unwrap_or("");
    assert!(example.starts_with("HTTP 201"), "{text}");
    assert_eq!(r.hostile.unexpected, origin.unexpected, "{text}");
    assert!(
        r.failures.iter().any(|f| f.contains("foreign_origin")),
        "{text}"
    );
    assert!(text.contains("verdict: FAIL"), "{text}");
    // The sessions the open origin let through were deleted again.
    assert_eq!(s.state.sessions().len(), 0);
}
