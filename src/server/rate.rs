//! Per-client token buckets: how often one address may create sessions or
//! fail authentication before it is answered 429 with a `Retry-After`.
//!
//! A bucket holds up to `burst` tokens and refills at `per_minute` tokens a
//! minute. The map of buckets is pruned of full ones when it grows, so a scan
//! from many addresses costs bounded memory.

use std::collections::HashMap;
use std::net::IpAddr;
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// A rate: `per_minute` sustained, `burst` at once. `per_minute == 0` turns
/// the limit off.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rate {
    pub per_minute: u32,
    pub burst: u32,
}

/// Buckets above this count are pruned of the full (idle) ones.
const PRUNE_ABOVE: usize = 4096;

#[derive(Debug, Clone, Copy)]
struct Bucket {
    tokens: f64,
    at: Instant,
}

/// Token buckets keyed by client address.
pub struct RateLimiter {
    rate: Rate,
    buckets: Mutex<HashMap<IpAddr, Bucket>>,
}

impl RateLimiter {
    pub fn new(rate: Rate) -> Self {
        Self {
            rate,
            buckets: Mutex::new(HashMap::new()),
        }
    }

    fn per_sec(&self) -> f64 {
        self.rate.per_minute as f64 / 60.0
    }

    fn refilled(&self, b: Bucket, now: Instant) -> Bucket {
        let tokens = (b.tokens + now.duration_since(b.at).as_secs_f64() * self.per_sec())
            .min(self.rate.burst as f64);
        Bucket { tokens, at: now }
    }

    /// Time until `key` has a whole token again.
    fn wait(&self, tokens: f64) -> Duration {
        Duration::from_secs_f64(((1.0 - tokens) / self.per_sec()).max(0.0))
    }

    /// Takes one token for `key`; `Err(wait)` when none is left.
    pub fn take(&self, key: IpAddr) -> Result<(), Duration> {
        if self.rate.per_minute == 0 {
            return Ok(());
        }
        let now = Instant::now();
        let mut map = self.buckets.lock().unwrap_or_else(|e| e.into_inner());
        if map.len() > PRUNE_ABOVE {
            let full = self.rate.burst as f64;
            map.retain(|_, b| self.refilled(*b, now).tokens < full);
        }
        let full = Bucket {
            tokens: self.rate.burst as f64,
            at: now,
        };
        let b = self.refilled(*map.get(&key).unwrap_or(&full), now);
        if b.tokens >= 1.0 {
            map.insert(
                key,
                Bucket {
                    tokens: b.tokens - 1.0,
                    at: now,
                },
            );
            Ok(())
        } else {
            map.insert(key, b);
            Err(self.wait(b.tokens))
        }
    }

    /// `Some(wait)` when `key` has no token left (nothing is taken).
    pub fn exhausted(&self, key: IpAddr) -> Option<Duration> {
        if self.rate.per_minute == 0 {
            return None;
        }
        let now = Instant::now();
        let map = self.buckets.lock().unwrap_or_else(|e| e.into_inner());
        let b = self.refilled(*map.get(&key)?, now);
        (b.tokens < 1.0).then(|| self.wait(b.tokens))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn burst_then_refused_with_the_refill_time_then_refilled() {
        let lim = RateLimiter::new(Rate {
            per_minute: 600, // one token per 100 ms
            burst: 3,
        });
        let a: IpAddr = [10, 0, 0, 1].into();
        let b: IpAddr = [10, 0, 0, 2].into();
        for _ in 0..3 {
            assert!(lim.take(a).is_ok());
        }
        let wait = lim
            .take(a)
            .expect_err("the fourth within the burst is refused");
        assert!(wait > Duration::from_millis(50) && wait <= Duration::from_millis(100));
        assert!(lim.exhausted(a).is_some());
        assert!(lim.take(b).is_ok(), "another address has its own bucket");
        std::thread::sleep(wait + Duration::from_millis(20));
        assert!(lim.exhausted(a).is_none());
        assert!(lim.take(a).is_ok());
    }

    #[test]
    fn zero_rate_is_off() {
        let lim = RateLimiter::new(Rate {
            per_minute: 0,
            burst: 0,
        });
        let a: IpAddr = [10, 0, 0, 1].into();
        for _ in 0..100 {
            assert!(lim.take(a).is_ok());
        }
        assert!(lim.exhausted(a).is_none());
    }

    #[test]
    fn many_addresses_are_pruned() {
        let lim = RateLimiter::new(Rate {
            per_minute: 60_000,
            burst: 1,
        });
        for i in 0..(PRUNE_ABOVE as u32 + 100) {
            let _ = lim.take(IpAddr::from(i.to_be_bytes()));
        }
        std::thread::sleep(Duration::from_millis(5));
        let _ = lim.take([1, 2, 3, 4].into());
        let n = lim.buckets.lock().map(|m| m.len()).unwrap_or(usize::MAX);
        assert!(n < 10, "{n} buckets kept");
    }
}
