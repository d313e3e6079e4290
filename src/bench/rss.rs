//! The server's resident memory during a soak: `VmRSS` of `/proc/PID/status`
//! sampled every second, summarised as the largest value of the first and
//! of the last minute. A server that leaks per request (frames, sessions,
//! refused bodies) shows a last-minute maximum well above the first one.

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

use super::soak::SoakError;

/// The growth the soak aims to stay within: last-minute max / first-minute max.
pub const TARGET_RATIO: f64 = 1.10;

/// `VmRSS` of process `pid`, in KiB (Linux).
pub fn read_vm_rss_kib(pid: u32) -> Result<u64, SoakError> {
    let path = format!("/proc/{pid}/status");
    let text = std::fs::read_to_string(&path).map_err(|e| SoakError::Rss {
        pid,
        message: format!("{path}: {e}"),
    })?;
    parse_vm_rss_kib(&text).ok_or_else(|| SoakError::Rss {
        pid,
        message: format!("{path} has no VmRSS line"),
    })
}

/// The `VmRSS:   1234 kB` line of a `/proc/PID/status` text.
pub fn parse_vm_rss_kib(status: &str) -> Option<u64> {
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.split_whitespace().next())
        .and_then(|v| v.parse().ok())
}

/// One sample: seconds since the soak started, KiB.
pub type Sample = (f64, u64);

/// Samples collected in the background until [`Sampler::stop`].
pub struct Sampler {
    samples: Arc<Mutex<Vec<Sample>>>,
    task: tokio::task::JoinHandle<()>,
}

impl Sampler {
    /// Samples `pid` every `every` from now, times counted from `start`. A
    /// failed read (the process is gone) is logged and ends the sampling.
    pub fn spawn(pid: u32, every: Duration, start: Instant) -> Self {
        let samples = Arc::new(Mutex::new(Vec::new()));
        let sink = samples.clone();
        let task = tokio::spawn(async move {
            let mut tick = tokio::time::interval(every);
            loop {
                tick.tick().await;
                match read_vm_rss_kib(pid) {
                    Ok(kib) => sink
                        .lock()
                        .unwrap_or_else(|e| e.into_inner())
                        .push((start.elapsed().as_secs_f64(), kib)),
                    Err(e) => {
                        tracing::warn!(error = %e, "cannot sample the server's memory; sampling stops");
                        return;
                    }
                }
            }
        });
        Self { samples, task }
    }

    /// The latest sample, for progress lines.
    pub fn last(&self) -> Option<Sample> {
        self.samples
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .last()
            .copied()
    }

    /// Every sample so far (sampling goes on).
    pub fn samples(&self) -> Vec<Sample> {
        self.samples
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .clone()
    }

    /// Stops sampling and returns every sample.
    pub fn stop(self) -> Vec<Sample> {
        self.task.abort();
        self.samples()
    }
}

/// Memory over one phase.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
pub struct RssSummary {
    pub samples: usize,
    /// Length of the windows compared, seconds (60, or less for a short phase).
    pub window_s: f64,
    /// Largest RSS of the phase's first window, MiB.
    pub first_window_max_mib: f64,
    /// Largest RSS of the phase's last window, MiB.
    pub last_window_max_mib: f64,
    /// last / first: 1.0 = no growth.
    pub ratio: f64,
    /// Whether `ratio` is within [`TARGET_RATIO`].
    pub within_target: bool,
    /// Largest RSS of the whole phase, MiB.
    pub max_mib: f64,
}

/// Summarises the samples of the phase `[from, to)` (seconds), comparing its
/// first and last `window` seconds. A phase shorter than two windows
/// compares its halves instead, so the two never overlap. `None` without
/// samples in both windows.
pub fn summarize(samples: &[Sample], from: f64, to: f64, window: f64) -> Option<RssSummary> {
    let phase: Vec<Sample> = samples
        .iter()
        .copied()
        .filter(|&(t, _)| t >= from && t < to)
        .collect();
    let window = window.min((to - from) / 2.0).max(0.0);
    let max_in = |a: f64, b: f64| {
        phase
            .iter()
            .filter(|&&(t, _)| t >= a && t < b)
            .map(|&(_, k)| k)
            .max()
    };
    let first = max_in(from, from + window)?;
    let last = max_in(to - window, to)?;
    let mib = |k: u64| k as f64 / 1024.0;
    let ratio = last as f64 / first.max(1) as f64;
    Some(RssSummary {
        samples: phase.len(),
        window_s: window,
        first_window_max_mib: mib(first),
        last_window_max_mib: mib(last),
        ratio,
        within_target: ratio <= TARGET_RATIO,
        max_mib: mib(phase.iter().map(|&(_, k)| k).max().unwrap_or(0)),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn vm_rss_is_read_from_the_status_text() {
        let text = "Name:\ttrackvla\nVmPeak:\t  900 kB\nVmRSS:\t  123456 kB\nThreads:\t9\n";
        assert_eq!(parse_vm_rss_kib(text), Some(123_456));
        assert_eq!(parse_vm_rss_kib("Name: x\n"), None);
        let me = read_vm_rss_kib(std::process::id()).unwrap();
        assert!(me > 0);
    }

    #[test]
    fn first_and_last_minutes_are_compared() {
        // 10 minutes, 100 MiB rising to 120 MiB over the last minute.
        let s: Vec<Sample> = (0..600)
            .map(|t| (t as f64, if t >= 540 { 120 * 1024 } else { 100 * 1024 }))
            .collect();
        let r = summarize(&s, 0.0, 600.0, 60.0).unwrap();
        assert_eq!(r.window_s, 60.0);
        assert_eq!(r.first_window_max_mib, 100.0);
        assert_eq!(r.last_window_max_mib, 120.0);
        assert!((r.ratio - 1.2).abs() < 1e-9 && !r.within_target);
        assert_eq!(r.samples, 600);
        // A 20 s phase compares its halves.
        let r = summarize(&s, 0.0, 20.0, 60.0).unwrap();
        assert_eq!(r.window_s, 10.0);
        assert!(r.within_target);
        assert!(summarize(&[], 0.0, 60.0, 60.0).is_none());
    }
}
