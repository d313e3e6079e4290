//! The hostile half of `trackvla bench --soak`: a cycle of bad requests, each
//! on its own connection, each with the answer the server's limits promise
//! (docs/SERVER.md, "Limits and errors"). An attack answered otherwise is
//! *unexpected*; the soak fails on any.
//!
//! The mix touches session creation only through refusals: the instruction
//! attacks are answered 4xx (a 429 of the per-address creation rate counts
//! as such, and is tallied apart), and an attack that does create a session
//! (a limit switched off) deletes it again, so the mix cannot exhaust
//! `--max-sessions` for the good robots.
//!
//! Attacks that hold a connection open (half-sent headers, the WebSocket
//! flood) are gated: at most `max_half_open` and one flood at a time, so the
//! mix never nears the server's connection cap.

use std::collections::BTreeMap;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};
use tokio::sync::Semaphore;

pub use super::attacks::{attack, Payloads, Target, LONG_INSTRUCTION_BYTES, OVERSIZED_BYTES};

/// One kind of bad request.
#[derive(
    Debug,
    Clone,
    Copy,
    PartialEq,
    Eq,
    PartialOrd,
    Ord,
    Hash,
    Serialize,
    Deserialize,
    clap::ValueEnum,
)]
#[serde(rename_all = "snake_case")]
#[value(rename_all = "snake_case")]
pub enum AttackKind {
    /// Raw TCP: a frame POST announcing `Content-Length` 9 MiB, no body → 413.
    OversizedBody,
    /// A JPEG cut in half (no end-of-image marker) → 400.
    CorruptJpeg,
    /// A PNG of 4096×8 (extreme aspect) → 4xx.
    WidePng,
    /// A 16-bit RGBA PNG of 4096×4096 (128 MiB of pixels in ~100 KB) → 4xx.
    HugePng16,
    /// Session creation with a 100 KB instruction → 4xx.
    LongInstruction,
    /// Session creation with an instruction holding `</s>` → 4xx.
    MarkerInstruction,
    /// Session creation with a JSON body sent as `text/plain` → 415.
    TextPlainSession,
    /// Session creation from a foreign browser `Origin` → 403.
    ForeignOrigin,
    /// A frame for a session that does not exist → 404.
    UnknownSession,
    /// Session creation with `Content-Type: application/json` and broken JSON → 400.
    BadJson,
    /// Raw TCP: request headers that never end → closed within the header
    /// timeout + 2 s.
    HalfSentHeaders,
    /// A WebSocket flooded with 1-byte text messages, replies unread →
    /// closed with 1008.
    WsFlood,
}

impl AttackKind {
    /// Every kind, in the order the mix cycles through them.
    pub const ALL: [AttackKind; 12] = [
        AttackKind::OversizedBody,
        AttackKind::CorruptJpeg,
        AttackKind::WidePng,
        AttackKind::HugePng16,
        AttackKind::LongInstruction,
        AttackKind::MarkerInstruction,
        AttackKind::TextPlainSession,
        AttackKind::ForeignOrigin,
        AttackKind::UnknownSession,
        AttackKind::BadJson,
        AttackKind::HalfSentHeaders,
        AttackKind::WsFlood,
    ];

    /// The snake-case name used in reports.
    pub fn name(self) -> &'static str {
        match self {
            AttackKind::OversizedBody => "oversized_body",
            AttackKind::CorruptJpeg => "corrupt_jpeg",
            AttackKind::WidePng => "wide_png",
            AttackKind::HugePng16 => "huge_png16",
            AttackKind::LongInstruction => "long_instruction",
            AttackKind::MarkerInstruction => "marker_instruction",
            AttackKind::TextPlainSession => "text_plain_session",
            AttackKind::ForeignOrigin => "foreign_origin",
            AttackKind::UnknownSession => "unknown_session",
            AttackKind::BadJson => "bad_json",
            AttackKind::HalfSentHeaders => "half_sent_headers",
            AttackKind::WsFlood => "ws_flood",
        }
    }

    /// The answer this attack must get from a server whose header timeout is
    /// `header_timeout`. The image and instruction cases accept any 4xx: the
    /// exact code depends on which limit refuses them first.
    pub fn expectation(self, header_timeout: Duration) -> Expectation {
        match self {
            AttackKind::OversizedBody => Expectation::Status(413),
            AttackKind::CorruptJpeg
            | AttackKind::WidePng
            | AttackKind::HugePng16
            | AttackKind::LongInstruction
            | AttackKind::MarkerInstruction => Expectation::ClientError,
            AttackKind::TextPlainSession => Expectation::Status(415),
            AttackKind::ForeignOrigin => Expectation::Status(403),
            AttackKind::UnknownSession => Expectation::Status(404),
            AttackKind::BadJson => Expectation::Status(400),
            AttackKind::HalfSentHeaders => {
                Expectation::ClosedWithin(header_timeout + Duration::from_secs(2))
            }
            AttackKind::WsFlood => Expectation::WsClose(1008),
        }
    }

    /// Whether the attack goes to `POST /v1/sessions`, where a 429 of the
    /// creation rate may answer before the body is judged.
    fn creates_session(self) -> bool {
        matches!(
            self,
            AttackKind::LongInstruction | AttackKind::MarkerInstruction
        )
    }
}

/// The answer an attack must get.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Expectation {
    /// This HTTP status.
    Status(u16),
    /// Any 4xx status.
    ClientError,
    /// The server closes the connection (with or without a reply) within this long.
    ClosedWithin(Duration),
    /// The WebSocket is closed with this close code.
    WsClose(u16),
}

impl std::fmt::Display for Expectation {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Expectation::Status(s) => write!(f, "HTTP {s}"),
            Expectation::ClientError => write!(f, "HTTP 4xx"),
            Expectation::ClosedWithin(d) => write!(f, "closed within {:.1} s", d.as_secs_f64()),
            Expectation::WsClose(c) => write!(f, "WebSocket close {c}"),
        }
    }
}

/// What an attack got.
#[derive(Debug, Clone, PartialEq)]
pub enum Outcome {
    /// An HTTP reply: status and the start of its body.
    Status { code: u16, body: String },
    /// The server closed the connection after this long, having sent `read`.
    Closed { after: Duration, read: String },
    /// The connection was still open after this long.
    Open { after: Duration },
    /// The WebSocket ended: the close code (`None`: no close frame), after
    /// `sent` flood messages.
    WsClosed { code: Option<u16>, sent: u64 },
    /// The attack could not be carried out (connection refused, a timeout).
    Failed(String),
}

impl std::fmt::Display for Outcome {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Outcome::Status { code, body } => write!(f, "HTTP {code}: {body}"),
            Outcome::Closed { after, read } => {
                write!(f, "closed after {:.2} s", after.as_secs_f64())?;
                if !read.is_empty() {
                    write!(f, " having sent {read:?}")?;
                }
                Ok(())
            }
            Outcome::Open { after } => write!(f, "still open after {:.1} s", after.as_secs_f64()),
            Outcome::WsClosed {
                code: Some(c),
                sent,
            } => {
                write!(f, "WebSocket closed with {c} after {sent} messages")
            }
            Outcome::WsClosed { code: None, sent } => {
                write!(
                    f,
                    "WebSocket ended without a close frame after {sent} messages"
                )
            }
            Outcome::Failed(m) => write!(f, "failed: {m}"),
        }
    }
}

/// Whether `got` is the answer `want` promises.
pub fn is_expected(want: Expectation, got: &Outcome) -> bool {
    match (want, got) {
        (Expectation::Status(s), Outcome::Status { code, .. }) => *code == s,
        (Expectation::ClientError, Outcome::Status { code, .. }) => (400..500).contains(code),
        (Expectation::ClosedWithin(limit), Outcome::Closed { after, .. }) => *after <= limit,
        (Expectation::WsClose(c), Outcome::WsClosed { code, .. }) => *code == Some(c),
        _ => false,
    }
}

/// The figures of one attack kind.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
pub struct AttackStats {
    pub kind: String,
    /// The answer it must get, e.g. `HTTP 413`.
    pub expected_answer: String,
    pub sent: u64,
    /// Answered as expected.
    pub expected: u64,
    pub unexpected: u64,
    /// Of the expected answers, 429s of the session-creation rate.
    pub rate_limited: u64,
    /// Longest time to the answer, milliseconds.
    pub max_ms: f64,
    /// The first unexpected answer, described.
    pub example_unexpected: Option<String>,
}

/// The hostile half of a soak.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
pub struct HostileReport {
    pub per_sec: f64,
    pub sent: u64,
    pub expected: u64,
    pub unexpected: u64,
    /// Ticks with no attack started: every gate full (a slow server).
    pub skipped: u64,
    /// Kinds left out of the mix (`--skip-attack`).
    #[serde(default)]
    pub left_out: Vec<String>,
    pub per_kind: Vec<AttackStats>,
}

/// Running tallies, shared by the attack tasks.
#[derive(Default)]
pub struct Tally(Mutex<BTreeMap<AttackKind, AttackStats>>);

impl Tally {
    /// Records `got` for `kind`; an unexpected answer is logged at once.
    pub fn record(&self, kind: AttackKind, want: Expectation, got: &Outcome, took: Duration) {
        let ok = is_expected(want, got);
        let mut m = self.0.lock().unwrap_or_else(|e| e.into_inner());
        let s = m.entry(kind).or_insert_with(|| AttackStats {
            kind: kind.name().into(),
            expected_answer: want.to_string(),
            ..Default::default()
        });
        s.sent += 1;
        s.max_ms = s.max_ms.max(took.as_secs_f64() * 1e3);
        if ok {
            s.expected += 1;
            if kind.creates_session() && matches!(got, Outcome::Status { code: 429, .. }) {
                s.rate_limited += 1;
            }
        } else {
            s.unexpected += 1;
            tracing::warn!(kind = kind.name(), want = %want, got = %got, "unexpected answer to an attack");
            if s.example_unexpected.is_none() {
                s.example_unexpected = Some(got.to_string());
            }
        }
    }

    /// (sent, unexpected) so far.
    pub fn totals(&self) -> (u64, u64) {
        let m = self.0.lock().unwrap_or_else(|e| e.into_inner());
        m.values()
            .fold((0, 0), |(a, b), s| (a + s.sent, b + s.unexpected))
    }

    fn report(&self, per_sec: f64, skipped: u64, left_out: &[AttackKind]) -> HostileReport {
        let m = self.0.lock().unwrap_or_else(|e| e.into_inner());
        let per_kind: Vec<AttackStats> = m.values().cloned().collect();
        HostileReport {
            per_sec,
            sent: per_kind.iter().map(|s| s.sent).sum(),
            expected: per_kind.iter().map(|s| s.expected).sum(),
            unexpected: per_kind.iter().map(|s| s.unexpected).sum(),
            skipped,
            left_out: left_out.iter().map(|k| k.name().to_string()).collect(),
            per_kind,
        }
    }
}

/// Settings of [`run_hostile`].
#[derive(Debug, Clone)]
pub struct HostileConfig {
    /// Attacks started per second.
    pub per_sec: f64,
    /// Start attacks until this long has passed.
    pub duration: Duration,
    /// Most half-sent-headers connections open at once.
    pub max_half_open: usize,
    /// Most attacks in flight at once.
    pub max_in_flight: usize,
    /// Kinds left out of the cycle.
    pub skip: Vec<AttackKind>,
}

/// Starts `per_sec` attacks a second for `duration`, cycling through
/// [`AttackKind::ALL`] (a kind whose gate is full is passed over for the
/// next), then waits for those in flight; tallies into `tally`.
pub async fn run_hostile(
    cfg: HostileConfig,
    target: Arc<Target>,
    payloads: Arc<Payloads>,
    tally: Arc<Tally>,
) -> HostileReport {
    let period = Duration::from_secs_f64(1.0 / cfg.per_sec.max(0.01));
    let until = Instant::now() + cfg.duration;
    let mut tick = tokio::time::interval(period);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let in_flight = Arc::new(Semaphore::new(cfg.max_in_flight.max(1)));
    let half_open = Arc::new(Semaphore::new(cfg.max_half_open.max(1)));
    let flood = Arc::new(Semaphore::new(1));
    let mut tasks = tokio::task::JoinSet::new();
    let mut next = 0usize;
    let mut skipped = 0u64;
    loop {
        tick.tick().await;
        if Instant::now() >= until {
            break;
        }
        while tasks.try_join_next().is_some() {}
        let Ok(slot) = in_flight.clone().try_acquire_owned() else {
            skipped += 1;
            continue;
        };
        let mut chosen = None;
        for _ in 0..AttackKind::ALL.len() {
            let kind = AttackKind::ALL[next % AttackKind::ALL.len()];
            next += 1;
            if cfg.skip.contains(&kind) {
                continue;
            }
            let gate = match kind {
                AttackKind::HalfSentHeaders => Some(half_open.clone().try_acquire_owned()),
                AttackKind::WsFlood => Some(flood.clone().try_acquire_owned()),
                _ => None,
            };
            match gate {
                Some(Err(_)) => continue,
                Some(Ok(permit)) => chosen = Some((kind, Some(permit))),
                None => chosen = Some((kind, None)),
            }
            break;
        }
        let Some((kind, gate)) = chosen else {
            skipped += 1;
            continue;
        };
        let (target, payloads, tally) = (target.clone(), payloads.clone(), tally.clone());
        tasks.spawn(async move {
            let _slot = slot;
            let _gate = gate;
            let want = kind.expectation(target.header_timeout);
            let t = Instant::now();
            let got = attack(kind, &target, &payloads).await;
            tally.record(kind, want, &got, t.elapsed());
        });
    }
    while tasks.join_next().await.is_some() {}
    tally.report(cfg.per_sec, skipped, &cfg.skip)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn status(code: u16) -> Outcome {
        Outcome::Status {
            code,
            body: String::new(),
        }
    }

    #[test]
    fn answers_are_judged_against_their_expectation() {
        let ht = Duration::from_millis(500);
        let e = |k: AttackKind| k.expectation(ht);
        assert!(is_expected(e(AttackKind::OversizedBody), &status(413)));
        assert!(!is_expected(e(AttackKind::OversizedBody), &status(400)));
        assert!(is_expected(e(AttackKind::WidePng), &status(400)));
        assert!(is_expected(e(AttackKind::WidePng), &status(422)));
        assert!(!is_expected(e(AttackKind::WidePng), &status(200)));
        assert!(!is_expected(e(AttackKind::HugePng16), &status(500)));
        assert!(is_expected(e(AttackKind::LongInstruction), &status(429)));
        assert!(is_expected(e(AttackKind::ForeignOrigin), &status(403)));
        // An origin allow-list of `*`: the session is made (or the type refused).
        assert!(!is_expected(e(AttackKind::ForeignOrigin), &status(201)));
        assert!(!is_expected(e(AttackKind::ForeignOrigin), &status(415)));
        assert!(!is_expected(e(AttackKind::UnknownSession), &status(200)));
        let closed = |ms| Outcome::Closed {
            after: Duration::from_millis(ms),
            read: String::new(),
        };
        assert!(is_expected(e(AttackKind::HalfSentHeaders), &closed(600)));
        assert!(!is_expected(e(AttackKind::HalfSentHeaders), &closed(2600)));
        assert!(!is_expected(
            e(AttackKind::HalfSentHeaders),
            &Outcome::Open {
                after: Duration::from_secs(3)
            }
        ));
        let ws = |code| Outcome::WsClosed { code, sent: 10 };
        assert!(is_expected(e(AttackKind::WsFlood), &ws(Some(1008))));
        assert!(!is_expected(e(AttackKind::WsFlood), &ws(Some(1000))));
        assert!(!is_expected(e(AttackKind::WsFlood), &ws(None)));
        assert!(!is_expected(
            e(AttackKind::BadJson),
            &Outcome::Failed("refused".into())
        ));
    }

    #[test]
    fn a_wrong_answer_is_tallied_with_an_example() {
        let tally = Tally::default();
        let want = Expectation::Status(403);
        tally.record(
            AttackKind::ForeignOrigin,
            want,
            &status(403),
            Duration::ZERO,
        );
        tally.record(
            AttackKind::ForeignOrigin,
            want,
            &Outcome::Status {
                code: 201,
                body: "{\"session_id\":\"x\"}".into(),
            },
            Duration::ZERO,
        );
        let rep = tally.report(1.0, 0, &[]);
        assert_eq!((rep.sent, rep.expected, rep.unexpected), (2, 1, 1));
        let k = &rep.per_kind[0];
        assert_eq!(k.kind, "foreign_origin");
        assert_eq!(k.expected_answer, "HTTP 403");
        assert!(k
            .example_unexpected
            .as_deref()
            .unwrap_or("")
            .starts_with("HTTP 201"));
    }

    #[test]
    fn payloads_are_what_the_attacks_claim() {
        let p = Payloads::build().unwrap();
        let dims = |b: &[u8]| {
            image::ImageReader::new(std::io::Cursor::new(b))
                .with_guessed_format()
                .unwrap()
                .into_dimensions()
                .unwrap()
        };
        assert_eq!(dims(&p.wide_png), (4096, 8));
        assert_eq!(dims(&p.huge_png16), (4096, 4096));
        assert!(p.huge_png16.len() < 1024 * 1024, "{}", p.huge_png16.len());
        assert!(p.long_instruction.len() >= LONG_INSTRUCTION_BYTES);
        assert!(!p.corrupt_jpeg.ends_with(&[0xFF, 0xD9]));
    }
}
