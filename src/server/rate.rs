//! Per-client token buckets: how often one address may create sessions or
//! fail authentication before it is answered 429 with a `Retry-After`.
//!
//! A bucket holds up to `burst` tokens and refills at `per_minute` tokens a
//! minute. IPv6 clients are keyed by their /64 (one host's addresses share a
//! bucket). The map is bounded: above [`MAX_BUCKETS`] it is pruned of full
//! buckets, then, if a scan from many addresses still fills it, of the
//! fullest half, so memory stays bounded whatever the number of addresses.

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

/// Most buckets kept; above it the map is pruned down to half.
pub const MAX_BUCKETS: usize = 8192;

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

    /// Drops full buckets, then the fullest until half the cap is left.
    fn prune(&self, map: &mut HashMap<IpAddr, Bucket>, now: Instant) {
        let full = self.rate.burst as f64;
        map.retain(|_, b| self.refilled(*b, now).tokens < full);
        if map.len() > MAX_BUCKETS / 2 {
            let mut tokens: Vec<(f64, IpAddr)> = map
                .iter()
                .map(|(k, b)| (self.refilled(*b, now).tokens, *k))
                .collect();
            tokens.sort_by(|a, b| a.0.total_cmp(&b.0));
            for (_, k) in &tokens[MAX_BUCKETS / 2..] {
                map.remove(k);
            }
        }
    }

    /// Takes one token for `key`; `Err(wait)` when none is left.
    pub fn take(&self, key: IpAddr) -> Result<(), Duration> {
        if self.rate.per_minute == 0 {
            return Ok(());
        }
        let key = bucket_key(key);
        let now = Instant::now();
        let mut map = self.buckets.lock().unwrap_or_else(|e| e.into_inner());
        if map.len() >= MAX_BUCKETS {
            self.prune(&mut map, now);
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
        let b = self.refilled(*map.get(&bucket_key(key))?, now);
        (b.tokens < 1.0).then(|| self.wait(b.tokens))
    }
}

/// The bucket of an address: itself for IPv4, its /64 for IPv6.
fn bucket_key(ip: IpAddr) -> IpAddr {
    match ip {
        IpAddr::V4(_) => ip,
        IpAddr::V6(v6) => {
            let bits = u128::from(v6) & !((1u128 << 64) - 1);
            IpAddr::V6(bits.into())
        }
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
        assert!(wait > Duration::ZERO && wait <= Duration::from_millis(100));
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
    fn a_scan_from_many_addresses_stays_bounded() {
        // Slow refill: no bucket is full again during the test, so pruning
        // must drop live ones too.
        let lim = RateLimiter::new(Rate {
            per_minute: 1,
            burst: 5,
        });
        for i in 0..(3 * MAX_BUCKETS as u32) {
            let _ = lim.take(IpAddr::from(i.to_be_bytes()));
        }
        let n = lim.buckets.lock().map(|m| m.len()).unwrap_or(usize::MAX);
        assert!(n <= MAX_BUCKETS, "{n} buckets kept");
        // A client that used up its bucket is among the emptiest: kept.
        let hot: IpAddr = [192, 168, 0, 1].into();
        for _ in 0..5 {
            let _ = lim.take(hot);
        }
        for i in 0..(2 * MAX_BUCKETS as u32) {
            let _ = lim.take(IpAddr::from((i + 1_000_000).to_be_bytes()));
        }
        assert!(lim.exhausted(hot).is_some(), "an empty bucket was pruned");
    }

    #[test]
    fn ipv6_hosts_share_their_slash_64() {
        let lim = RateLimiter::new(Rate {
            per_minute: 1,
            burst: 2,
        });
        let a: IpAddr = "2001:db8:1:2::1".parse().unwrap_or(IpAddr::from([0u8; 16]));
        let b: IpAddr = "2001:db8:1:2:ffff::9"
            .parse()
            .unwrap_or(IpAddr::from([0u8; 16]));
        let other: IpAddr = "2001:db8:1:3::1".parse().unwrap_or(IpAddr::from([0u8; 16]));
        assert!(lim.take(a).is_ok());
        assert!(lim.take(b).is_ok());
        assert!(lim.take(a).is_err(), "the /64 shares one bucket");
        assert!(lim.take(other).is_ok());
    }
}
