//! The Lua scripts the store runs, each one atomic on the redis server.
//!
//! Keys of a session, in this order for every script: `KEYS[1]` its meta
//! hash, `KEYS[2]` its history list, `KEYS[3]` its lease, `KEYS[4]` the
//! fleet's live-session set (member = session id, score = last use in ms),
//! `KEYS[5]` its tombstone (set by DELETE for a TTL, so that no replica's
//! write-back brings a deleted session back).
//!
//! Meta fields: `instruction`, `noise`, `created_ms`, `last_seen_ms`,
//! `version` (bumped by every frame, instruction change and write-back),
//! `next_index`, `idem_key` / `idem_reply` (the last frame's idempotency key
//! and its reply) and `last_token` (the lease token of the last commit, so a
//! replica whose commit reply was lost can tell its own write from another's).

use std::sync::LazyLock;

use redis::Script;

/// ARGV: id, now_ms, ttl_ms, max_sessions, instruction, noise.
/// → `{1, 1}` created (version 1), or `{0, ms}` full, `ms` until the least
/// recently used session expires.
pub static CREATE: LazyLock<Script> = LazyLock::new(|| {
    Script::new(
        r#"
local now, ttl = tonumber(ARGV[2]), tonumber(ARGV[3])
redis.call('ZREMRANGEBYSCORE', KEYS[4], '-inf', now - ttl)
if redis.call('ZCARD', KEYS[4]) >= tonumber(ARGV[4]) then
  local oldest = redis.call('ZRANGE', KEYS[4], 0, 0, 'WITHSCORES')
  return {0, math.max(0, tonumber(oldest[2]) + ttl - now)}
end
redis.call('HSET', KEYS[1], 'instruction', ARGV[5], 'noise', ARGV[6], 'created_ms', ARGV[2],
  'last_seen_ms', ARGV[2], 'version', 1, 'next_index', 0)
redis.call('PEXPIRE', KEYS[1], ttl)
redis.call('ZADD', KEYS[4], now, ARGV[1])
return {1, 1}
"#,
    )
});

/// ARGV: token, lease_ms, ttl_ms, now_ms, id, idempotency key (`''` none).
/// → `{'gone'}`, `{'replay', reply}` (that key's frame was answered),
/// `{'busy', lease ms left}`, or `{'ok', version}` with the lease taken.
pub static BEGIN: LazyLock<Script> = LazyLock::new(|| {
    Script::new(
        r#"
if redis.call('EXISTS', KEYS[1]) == 0 then return {'gone'} end
if ARGV[6] ~= '' and redis.call('HGET', KEYS[1], 'idem_key') == ARGV[6] then
  return {'replay', redis.call('HGET', KEYS[1], 'idem_reply')}
end
if not redis.call('SET', KEYS[3], ARGV[1], 'NX', 'PX', ARGV[2]) then
  return {'busy', tostring(redis.call('PTTL', KEYS[3]))}
end
redis.call('HSET', KEYS[1], 'last_seen_ms', ARGV[4])
redis.call('PEXPIRE', KEYS[1], ARGV[3])
redis.call('PEXPIRE', KEYS[2], ARGV[3])
redis.call('ZADD', KEYS[4], ARGV[4], ARGV[5])
return {'ok', redis.call('HGET', KEYS[1], 'version')}
"#,
    )
});

/// ARGV: token, lease_ms. → 1 renewed, 0 the lease is not ours any more.
pub static RENEW: LazyLock<Script> = LazyLock::new(|| {
    Script::new(
        r#"
if redis.call('GET', KEYS[3]) == ARGV[1] then
  redis.call('PEXPIRE', KEYS[3], ARGV[2])
  return 1
end
return 0
"#,
    )
});

/// ARGV: token. Frees the lease if it is still ours.
pub static RELEASE: LazyLock<Script> = LazyLock::new(|| {
    Script::new(
        r#"
if redis.call('GET', KEYS[3]) == ARGV[1] then redis.call('DEL', KEYS[3]) end
return 1
"#,
    )
});

/// ARGV: token, ttl_ms, now_ms, id, expected version, window, next_index,
/// idempotency key, reply, frame bytes.
/// → `{'lost'}` (the lease expired: the frame is not counted), `{'gone'}`,
/// or `{'ok', new version, 1 if nothing else changed the session since
/// the version this replica read, else 0}`; the lease is freed.
pub static COMMIT: LazyLock<Script> = LazyLock::new(|| {
    Script::new(
        r#"
if redis.call('GET', KEYS[3]) ~= ARGV[1] then return {'lost'} end
redis.call('DEL', KEYS[3])
if redis.call('EXISTS', KEYS[1]) == 0 then return {'gone'} end
local prev = redis.call('HGET', KEYS[1], 'version')
local window = tonumber(ARGV[6])
if window > 0 then
  redis.call('RPUSH', KEYS[2], ARGV[10])
  redis.call('LTRIM', KEYS[2], -window, -1)
  redis.call('PEXPIRE', KEYS[2], ARGV[2])
else
  redis.call('DEL', KEYS[2])
end
local v = redis.call('HINCRBY', KEYS[1], 'version', 1)
redis.call('HSET', KEYS[1], 'next_index', ARGV[7], 'last_seen_ms', ARGV[3],
  'idem_key', ARGV[8], 'idem_reply', ARGV[9], 'last_token', ARGV[1])
redis.call('PEXPIRE', KEYS[1], ARGV[2])
redis.call('ZADD', KEYS[4], ARGV[3], ARGV[4])
local clean = 0
if prev == ARGV[5] then clean = 1 end
return {'ok', v, clean}
"#,
    )
});

/// ARGV: instruction, now_ms, ttl_ms, id. → the new version, or -1 when the
/// session is gone.
pub static SET_INSTRUCTION: LazyLock<Script> = LazyLock::new(|| {
    Script::new(
        r#"
if redis.call('EXISTS', KEYS[1]) == 0 then return -1 end
redis.call('HSET', KEYS[1], 'instruction', ARGV[1], 'last_seen_ms', ARGV[2])
redis.call('PEXPIRE', KEYS[1], ARGV[3])
redis.call('PEXPIRE', KEYS[2], ARGV[3])
redis.call('ZADD', KEYS[4], ARGV[2], ARGV[4])
return redis.call('HINCRBY', KEYS[1], 'version', 1)
"#,
    )
});

/// ARGV: id, ttl_ms. → 1 if the session existed. Leaves a tombstone for a TTL.
pub static DELETE: LazyLock<Script> = LazyLock::new(|| {
    Script::new(
        r#"
local n = redis.call('DEL', KEYS[1], KEYS[2], KEYS[3])
redis.call('ZREM', KEYS[4], ARGV[1])
redis.call('SET', KEYS[5], '1', 'PX', ARGV[2])
if n > 0 then return 1 end
return 0
"#,
    )
});

/// ARGV: id, now_ms, ttl_ms, instruction, noise, next_index, created_ms,
/// idempotency key, reply, the version the replica last saw, its lease
/// token, the token of a commit whose reply it lost (`''` none), a random
/// version jump, then each history frame, oldest first.
///
/// Replaces the session's state with a replica's (frames it answered while
/// the store was unreachable) → the new version; -1 when another replica
/// changed the session meanwhile or it was deleted (nothing is written); -2
/// while another frame holds its lease (try again later). A session the
/// store lost (restarted empty, or expired) is recreated, its version jumped
/// by the random amount so that no copy elsewhere holds a version it reuses.
pub static WRITE_BACK: LazyLock<Script> = LazyLock::new(|| {
    Script::new(
        r#"
if redis.call('EXISTS', KEYS[5]) == 1 then return -1 end
local lease = redis.call('GET', KEYS[3])
if lease and lease ~= ARGV[11] then return -2 end
local seen = tonumber(ARGV[10])
local stored = redis.call('HGET', KEYS[1], 'version')
local v
if stored then
  stored = tonumber(stored)
  local own = ARGV[12] ~= '' and stored == seen + 1
    and redis.call('HGET', KEYS[1], 'last_token') == ARGV[12]
  if stored ~= seen and not own then return -1 end
  v = stored + 1
else
  v = seen + 1 + tonumber(ARGV[13])
end
redis.call('DEL', KEYS[2])
for i = 14, #ARGV do redis.call('RPUSH', KEYS[2], ARGV[i]) end
redis.call('HSETNX', KEYS[1], 'created_ms', ARGV[7])
redis.call('HSET', KEYS[1], 'instruction', ARGV[4], 'noise', ARGV[5], 'next_index', ARGV[6],
  'last_seen_ms', ARGV[2], 'idem_key', ARGV[8], 'idem_reply', ARGV[9], 'version', v,
  'last_token', ARGV[11])
redis.call('PEXPIRE', KEYS[1], ARGV[3])
if #ARGV >= 14 then redis.call('PEXPIRE', KEYS[2], ARGV[3]) end
redis.call('ZADD', KEYS[4], ARGV[2], ARGV[1])
return v
"#,
    )
});

/// ARGV: now_ms, ttl_ms, id. Keeps a session in use (an open stream) alive.
pub static TOUCH: LazyLock<Script> = LazyLock::new(|| {
    Script::new(
        r#"
if redis.call('EXISTS', KEYS[1]) == 0 then return 0 end
redis.call('HSET', KEYS[1], 'last_seen_ms', ARGV[1])
redis.call('PEXPIRE', KEYS[1], ARGV[2])
redis.call('PEXPIRE', KEYS[2], ARGV[2])
redis.call('ZADD', KEYS[4], ARGV[1], ARGV[3])
return 1
"#,
    )
});
