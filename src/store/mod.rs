//! The shared session store of a fleet: session state outside the process,
//! in redis, so any replica can answer any session and a session survives
//! the replica that served it (`trackvla serve --session-store redis://…`).
//!
//! Per session the store holds everything that decides its answers: the
//! instruction, the noise setting, created / last-seen times, a version
//! (bumped by every frame, instruction change and write-back), the next frame
//! index, the last frame's idempotency key and reply, and the history
//! window's coarse tokens in the compute dtype ([`codec`], one list entry per
//! frame, trimmed to the window). Every key lives for the session TTL and is
//! namespaced by the model's fingerprint, so replicas of two models (a
//! rolling upgrade) never read each other's tokens.
//!
//! A replica keeps its own copy as a cache. Each frame takes the session's
//! lease (one script: lease + version in one round trip), reloads the
//! session only when the version moved, and commits the new frame's tokens
//! with the lease (a second script), so frames of one session are answered
//! one at a time across the fleet, each seeing the history through the frame
//! before it. The lease is short and renewed while the frame runs, so a
//! replica that dies holding it delays the session by at most a lease.
//!
//! Every method fails with [`StoreError::Unavailable`] when redis cannot be
//! reached or answer in time; the server then decides what it can still
//! serve (see `docs/SERVER.md`, "Fleet"). Messages never contain the store's
//! URL (it may hold a password).

pub mod codec;
mod scripts;

use std::time::{Duration, SystemTime, UNIX_EPOCH};

use candle_core::{DType, Device};
use redis::aio::{ConnectionManager, ConnectionManagerConfig};
use redis::{Script, Value};

use crate::model::{HistoryFrame, Noise};

/// Why the store could not do what was asked.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    /// Redis is unreachable, too slow, or refused the command.
    #[error("session store unavailable: {0}")]
    Unavailable(String),
    /// Something stored could not be read back.
    #[error("session store holds unreadable data: {0}")]
    Codec(String),
    /// The store answered something this version does not understand.
    #[error("session store gave an unexpected reply: {0}")]
    Protocol(String),
    #[error("bad session store address: {0}")]
    Address(String),
}

impl From<redis::RedisError> for StoreError {
    fn from(e: redis::RedisError) -> Self {
        // The error's text names the failing operation, never the URL.
        StoreError::Unavailable(e.to_string())
    }
}

/// Settings of the store; the same on every replica of a fleet. Its
/// `Debug` form hides the URL (it may hold a password).
#[derive(Clone)]
pub struct StoreConfig {
    /// `redis://[:PASSWORD@]HOST:PORT[/DB]`.
    pub url: String,
    /// The model's fingerprint ([`crate::model::fingerprint`]).
    pub namespace: String,
    /// Idle time after which a session's keys expire.
    pub ttl: Duration,
    /// Most live sessions across the fleet.
    pub max_sessions: usize,
    /// History frames kept per session (the model's window).
    pub window: usize,
    /// How long a frame's lease lasts without renewal.
    pub lease: Duration,
    /// Longest wait for one redis reply.
    pub timeout: Duration,
}

impl std::fmt::Debug for StoreConfig {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("StoreConfig")
            .field("url", &"<hidden>")
            .field("namespace", &self.namespace)
            .field("ttl", &self.ttl)
            .field("max_sessions", &self.max_sessions)
            .field("window", &self.window)
            .field("lease", &self.lease)
            .field("timeout", &self.timeout)
            .finish()
    }
}

/// What [`Store::create`] did.
#[derive(Debug, PartialEq, Eq)]
pub enum Created {
    Yes,
    /// At the fleet-wide cap; the least recently used session expires in this long.
    Full {
        retry_after: Duration,
    },
}

/// What [`Store::begin`] found.
#[derive(Debug, PartialEq, Eq)]
pub enum Begin {
    /// The lease is taken; the stored session is at this version.
    Ready { version: u64 },
    /// Another frame holds the lease for up to this long.
    Busy { wait: Duration },
    /// The frame with this idempotency key was already answered: its reply.
    Replay(String),
    /// The session was deleted or expired.
    Gone,
}

/// What [`Store::commit`] did.
#[derive(Debug, PartialEq, Eq)]
pub enum Commit {
    /// Stored; the session is now at `version`. `clean`: nothing else changed
    /// it since the version this replica read (else its cache is stale).
    Done {
        version: u64,
        clean: bool,
    },
    /// The lease expired meanwhile; the frame was not stored.
    Lost,
    Gone,
}

/// What [`Store::write_back`] did.
#[derive(Debug, PartialEq, Eq)]
pub enum WriteBack {
    /// Stored; the session is now at this version.
    Done(u64),
    /// Another replica changed the session meanwhile, or it was deleted:
    /// nothing was written (the store's state wins).
    Conflict,
    /// Another frame holds the session's lease; try again later.
    Busy,
}

/// A session as stored.
pub struct StoredSession {
    pub instruction: String,
    pub noise: Noise,
    pub created_ms: u64,
    pub version: u64,
    pub next_index: u64,
    /// The last frame's idempotency key and reply.
    pub last_reply: Option<(String, String)>,
    /// Oldest first.
    pub history: Vec<HistoryFrame>,
}

/// A session's full state as one replica holds it, written back after an
/// outage ([`Store::write_back`]).
pub struct Snapshot<'a> {
    /// The stored version this replica's copy started from.
    pub seen_version: u64,
    /// The lease token the write-back runs under (its frame's, or a fresh one).
    pub token: &'a str,
    /// The token of a commit of this replica whose reply was lost (it may
    /// have been stored).
    pub uncertain_commit: Option<&'a str>,
    pub instruction: &'a str,
    pub noise: &'a Noise,
    pub created_ms: u64,
    pub next_index: u64,
    pub last_reply: Option<&'a (String, String)>,
    pub history: Vec<&'a HistoryFrame>,
}

/// The frame a replica commits.
pub struct NewFrame<'a> {
    pub token: &'a str,
    pub expected_version: u64,
    pub next_index: u64,
    pub tokens: &'a HistoryFrame,
    /// Idempotency key and reply JSON.
    pub reply: Option<(&'a str, &'a str)>,
}

/// Milliseconds since the Unix epoch (the store's clock for last use).
pub fn now_ms() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as u64)
}

/// A connection to the fleet's store; cheap to clone.
#[derive(Clone)]
pub struct Store {
    con: ConnectionManager,
    config: StoreConfig,
}

fn ms(d: Duration) -> u64 {
    d.as_millis().max(1) as u64
}

fn bulk_str(v: &Value) -> Option<String> {
    match v {
        Value::BulkString(b) => String::from_utf8(b.clone()).ok(),
        Value::SimpleString(s) => Some(s.clone()),
        Value::Int(i) => Some(i.to_string()),
        _ => None,
    }
}

fn int(v: &Value) -> Option<i64> {
    match v {
        Value::Int(i) => Some(*i),
        other => bulk_str(other).and_then(|s| s.parse().ok()),
    }
}

fn unexpected(op: &str, v: &Value) -> StoreError {
    StoreError::Protocol(format!("to {op}: {v:?}"))
}

impl Store {
    /// Connects lazily: the server starts even while redis is down (and
    /// serves as described in the module doc), and reconnects by itself.
    pub fn connect(config: StoreConfig) -> Result<Self, StoreError> {
        let client = redis::Client::open(config.url.as_str())
            .map_err(|e| StoreError::Address(e.to_string()))?;
        let mgr = ConnectionManagerConfig::new()
            .set_connection_timeout(Some(config.timeout))
            .set_response_timeout(Some(config.timeout))
            .set_number_of_retries(1)
            .set_max_delay(Duration::from_millis(500));
        let con = ConnectionManager::new_lazy_with_config(client, mgr)
            .map_err(|e| StoreError::Address(e.to_string()))?;
        Ok(Self { con, config })
    }

    pub fn config(&self) -> &StoreConfig {
        &self.config
    }

    fn key(&self, kind: &str, id: &str) -> String {
        format!("trackvla:{}:{kind}:{id}", self.config.namespace)
    }

    fn live_key(&self) -> String {
        format!("trackvla:{}:live", self.config.namespace)
    }

    /// The five keys of session `id`, in the scripts' order.
    fn keys(&self, id: &str) -> [String; 5] {
        [
            self.key("meta", id),
            self.key("hist", id),
            self.key("lease", id),
            self.live_key(),
            self.key("deleted", id),
        ]
    }

    async fn run(&self, script: &Script, id: &str, args: &[&[u8]]) -> Result<Value, StoreError> {
        let mut inv = script.prepare_invoke();
        for k in self.keys(id) {
            inv.key(k);
        }
        for a in args {
            inv.arg(*a);
        }
        let mut con = self.con.clone();
        Ok(inv.invoke_async(&mut con).await?)
    }

    /// Answers when redis does.
    pub async fn ping(&self) -> Result<(), StoreError> {
        let mut con = self.con.clone();
        let _: String = redis::cmd("PING").query_async(&mut con).await?;
        Ok(())
    }

    /// Creates session `id`, unless the fleet holds `max_sessions` live ones.
    pub async fn create(
        &self,
        id: &str,
        instruction: &str,
        noise: &Noise,
        now_ms: u64,
    ) -> Result<Created, StoreError> {
        let c = &self.config;
        let v = self
            .run(
                &scripts::CREATE,
                id,
                &[
                    id.as_bytes(),
                    now_ms.to_string().as_bytes(),
                    ms(c.ttl).to_string().as_bytes(),
                    c.max_sessions.to_string().as_bytes(),
                    instruction.as_bytes(),
                    codec::encode_noise(noise)?.as_bytes(),
                ],
            )
            .await?;
        match &v {
            Value::Array(a) if a.len() == 2 => match (int(&a[0]), int(&a[1])) {
                (Some(1), _) => Ok(Created::Yes),
                (Some(0), Some(wait)) => Ok(Created::Full {
                    retry_after: Duration::from_millis(wait.max(0) as u64),
                }),
                _ => Err(unexpected("create", &v)),
            },
            _ => Err(unexpected("create", &v)),
        }
    }

    /// Takes session `id`'s lease with `token` for a frame, or says why not.
    pub async fn begin(
        &self,
        id: &str,
        token: &str,
        idempotency_key: Option<&str>,
        now_ms: u64,
    ) -> Result<Begin, StoreError> {
        let c = &self.config;
        let v = self
            .run(
                &scripts::BEGIN,
                id,
                &[
                    token.as_bytes(),
                    ms(c.lease).to_string().as_bytes(),
                    ms(c.ttl).to_string().as_bytes(),
                    now_ms.to_string().as_bytes(),
                    id.as_bytes(),
                    idempotency_key.unwrap_or("").as_bytes(),
                ],
            )
            .await?;
        let Value::Array(a) = &v else {
            return Err(unexpected("begin", &v));
        };
        let tag = a.first().and_then(bulk_str);
        match (tag.as_deref(), a.get(1)) {
            (Some("gone"), _) => Ok(Begin::Gone),
            (Some("replay"), Some(r)) => bulk_str(r)
                .map(Begin::Replay)
                .ok_or_else(|| unexpected("begin", &v)),
            (Some("busy"), Some(w)) => Ok(Begin::Busy {
                wait: Duration::from_millis(int(w).unwrap_or(0).max(0) as u64),
            }),
            (Some("ok"), Some(ver)) => int(ver)
                .map(|version| Begin::Ready {
                    version: version as u64,
                })
                .ok_or_else(|| unexpected("begin", &v)),
            _ => Err(unexpected("begin", &v)),
        }
    }

    /// Extends the lease while the frame runs; false when it is no longer ours.
    pub async fn renew(&self, id: &str, token: &str) -> Result<bool, StoreError> {
        let lease = ms(self.config.lease).to_string();
        let v = self
            .run(&scripts::RENEW, id, &[token.as_bytes(), lease.as_bytes()])
            .await?;
        Ok(int(&v) == Some(1))
    }

    /// Frees the lease (a frame that failed before its commit).
    pub async fn release(&self, id: &str, token: &str) -> Result<(), StoreError> {
        self.run(&scripts::RELEASE, id, &[token.as_bytes()]).await?;
        Ok(())
    }

    /// Stores a frame's tokens and reply under the lease, and frees it.
    pub async fn commit(&self, id: &str, f: NewFrame<'_>) -> Result<Commit, StoreError> {
        let c = &self.config;
        let blob = codec::encode_frame(f.tokens)?;
        let (key, reply) = f.reply.unwrap_or(("", ""));
        let v = self
            .run(
                &scripts::COMMIT,
                id,
                &[
                    f.token.as_bytes(),
                    ms(c.ttl).to_string().as_bytes(),
                    now_ms().to_string().as_bytes(),
                    id.as_bytes(),
                    f.expected_version.to_string().as_bytes(),
                    c.window.to_string().as_bytes(),
                    f.next_index.to_string().as_bytes(),
                    key.as_bytes(),
                    reply.as_bytes(),
                    &blob,
                ],
            )
            .await?;
        let Value::Array(a) = &v else {
            return Err(unexpected("commit", &v));
        };
        match (a.first().and_then(bulk_str).as_deref(), a.get(1), a.get(2)) {
            (Some("lost"), _, _) => Ok(Commit::Lost),
            (Some("gone"), _, _) => Ok(Commit::Gone),
            (Some("ok"), Some(ver), Some(clean)) => match (int(ver), int(clean)) {
                (Some(version), Some(clean)) => Ok(Commit::Done {
                    version: version as u64,
                    clean: clean == 1,
                }),
                _ => Err(unexpected("commit", &v)),
            },
            _ => Err(unexpected("commit", &v)),
        }
    }

    /// The stored version of session `id`; `None` if it is gone.
    pub async fn version(&self, id: &str) -> Result<Option<u64>, StoreError> {
        let mut con = self.con.clone();
        let v: Option<u64> = redis::cmd("HGET")
            .arg(self.key("meta", id))
            .arg("version")
            .query_async(&mut con)
            .await?;
        Ok(v)
    }

    /// Session `id` as stored, its history decoded onto `device`; `None` if
    /// it is unknown or expired.
    pub async fn load(
        &self,
        id: &str,
        dtype: DType,
        device: &Device,
    ) -> Result<Option<StoredSession>, StoreError> {
        let mut con = self.con.clone();
        let (meta, hist): (std::collections::HashMap<String, Vec<u8>>, Vec<Vec<u8>>) =
            redis::pipe()
                .atomic()
                .cmd("HGETALL")
                .arg(self.key("meta", id))
                .cmd("LRANGE")
                .arg(self.key("hist", id))
                .arg(0)
                .arg(-1)
                .query_async(&mut con)
                .await?;
        if meta.is_empty() {
            return Ok(None);
        }
        let text = |k: &str| -> Result<String, StoreError> {
            meta.get(k)
                .and_then(|b| String::from_utf8(b.clone()).ok())
                .ok_or_else(|| StoreError::Codec(format!("session `{id}` has no `{k}`")))
        };
        let number = |k: &str| -> Result<u64, StoreError> {
            text(k)?
                .parse()
                .map_err(|_| StoreError::Codec(format!("session `{id}`: `{k}` is not a number")))
        };
        let last_reply = match (text("idem_key"), text("idem_reply")) {
            (Ok(k), Ok(r)) if !k.is_empty() => Some((k, r)),
            _ => None,
        };
        let history = hist
            .iter()
            .map(|b| codec::decode_frame(b, dtype, device))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Some(StoredSession {
            instruction: text("instruction")?,
            noise: codec::decode_noise(&text("noise")?)?,
            created_ms: number("created_ms").unwrap_or(0),
            version: number("version")?,
            next_index: number("next_index")?,
            last_reply,
            history,
        }))
    }

    /// Changes session `id`'s instruction → its new version, `None` if gone.
    pub async fn set_instruction(
        &self,
        id: &str,
        instruction: &str,
    ) -> Result<Option<u64>, StoreError> {
        let (now, ttl) = (now_ms().to_string(), ms(self.config.ttl).to_string());
        let v = self
            .run(
                &scripts::SET_INSTRUCTION,
                id,
                &[
                    instruction.as_bytes(),
                    now.as_bytes(),
                    ttl.as_bytes(),
                    id.as_bytes(),
                ],
            )
            .await?;
        match int(&v) {
            Some(n) if n >= 0 => Ok(Some(n as u64)),
            Some(_) => Ok(None),
            None => Err(unexpected("set_instruction", &v)),
        }
    }

    /// Deletes session `id`; false if it was unknown or expired.
    pub async fn delete(&self, id: &str) -> Result<bool, StoreError> {
        let ttl = ms(self.config.ttl).to_string();
        let v = self
            .run(&scripts::DELETE, id, &[id.as_bytes(), ttl.as_bytes()])
            .await?;
        Ok(int(&v) == Some(1))
    }

    /// Replaces session `id`'s stored state with `s`.
    pub async fn write_back(&self, id: &str, s: Snapshot<'_>) -> Result<WriteBack, StoreError> {
        let c = &self.config;
        let (key, reply) = s
            .last_reply
            .map_or(("", ""), |(k, r)| (k.as_str(), r.as_str()));
        let head: Vec<Vec<u8>> = [
            id.to_string(),
            now_ms().to_string(),
            ms(c.ttl).to_string(),
            s.instruction.to_string(),
            codec::encode_noise(s.noise)?,
            s.next_index.to_string(),
            s.created_ms.to_string(),
            key.to_string(),
            reply.to_string(),
            s.seen_version.to_string(),
            s.token.to_string(),
            s.uncertain_commit.unwrap_or("").to_string(),
            // 2^20 … 2^40: far past any version a copy elsewhere can hold.
            rand::random_range((1u64 << 20)..(1u64 << 40)).to_string(),
        ]
        .into_iter()
        .map(String::into_bytes)
        .collect();
        let frames = s
            .history
            .iter()
            .map(|f| codec::encode_frame(f))
            .collect::<Result<Vec<_>, _>>()?;
        let args: Vec<&[u8]> = head
            .iter()
            .chain(frames.iter())
            .map(Vec::as_slice)
            .collect();
        let v = self.run(&scripts::WRITE_BACK, id, &args).await?;
        match int(&v) {
            Some(n) if n >= 0 => Ok(WriteBack::Done(n as u64)),
            Some(-2) => Ok(WriteBack::Busy),
            Some(_) => Ok(WriteBack::Conflict),
            None => Err(unexpected("write_back", &v)),
        }
    }

    /// Keeps sessions in use here (open streams) from expiring in the store.
    pub async fn touch(&self, ids: &[String]) -> Result<(), StoreError> {
        let ttl = ms(self.config.ttl).to_string();
        let now = now_ms().to_string();
        for id in ids {
            self.run(
                &scripts::TOUCH,
                id,
                &[now.as_bytes(), ttl.as_bytes(), id.as_bytes()],
            )
            .await?;
        }
        Ok(())
    }

    /// Live sessions across the fleet.
    pub async fn count(&self) -> Result<u64, StoreError> {
        let mut con = self.con.clone();
        let since = now_ms().saturating_sub(ms(self.config.ttl));
        let n: u64 = redis::cmd("ZCOUNT")
            .arg(self.live_key())
            .arg(since)
            .arg("+inf")
            .query_async(&mut con)
            .await?;
        Ok(n)
    }
}
