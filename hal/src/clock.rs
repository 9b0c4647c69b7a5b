//! Clocks. Real devices run on [`SystemClock`]; the simulated rig runs on a [`SimClock`], whose
//! time only moves when the thread driving the rig sleeps on it, so a capture that takes
//! minutes on a real rig takes seconds in a test, and every run with a seed is repeatable.

use std::sync::atomic::{AtomicI64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Nanoseconds on some clock; which clock is always said where it is stored.
pub type TimeNs = i64;

/// A host clock: what the capture session stamps and waits with.
pub trait Clock: Send + Sync + std::fmt::Debug {
    /// Now, in nanoseconds since the clock's epoch.
    fn now_ns(&self) -> TimeNs;
    /// Waits `duration` on this clock.
    fn sleep(&self, duration: Duration);
}

/// The host's monotonic clock. Every `SystemClock` of a process counts from the same epoch
/// (the first one made), so devices stamped by different instances share one time line.
#[derive(Debug)]
pub struct SystemClock {
    start: Instant,
}

impl SystemClock {
    pub fn new() -> Self {
        static EPOCH: std::sync::OnceLock<Instant> = std::sync::OnceLock::new();
        SystemClock {
            start: *EPOCH.get_or_init(Instant::now),
        }
    }
}

impl Default for SystemClock {
    fn default() -> Self {
        Self::new()
    }
}

impl Clock for SystemClock {
    fn now_ns(&self) -> TimeNs {
        self.start.elapsed().as_nanos() as TimeNs
    }
    fn sleep(&self, duration: Duration) {
        std::thread::sleep(duration);
    }
}

/// Simulated time. `sleep` advances it at once (unthrottled) or after `duration / speed` of real
/// time (throttled, e.g. to watch a capture or to kill one mid-way in a test).
///
/// Only the thread driving the rig should sleep on it; simulated devices running in other
/// threads (the turntable firmware) only read it.
#[derive(Debug)]
pub struct SimClock {
    now: AtomicI64,
    /// Real-time factor: `None` runs as fast as possible.
    speed: Option<f64>,
}

impl SimClock {
    /// A clock starting at `start_ns`; `speed` as in [`SimClock`].
    pub fn new(start_ns: TimeNs, speed: Option<f64>) -> Arc<Self> {
        Arc::new(SimClock {
            now: AtomicI64::new(start_ns),
            speed: speed.filter(|s| s.is_finite() && *s > 0.0),
        })
    }

    /// Moves the clock forward by `duration` without waiting.
    pub fn advance(&self, duration: Duration) {
        self.now
            .fetch_add(duration.as_nanos() as TimeNs, Ordering::SeqCst);
    }
}

impl Clock for SimClock {
    fn now_ns(&self) -> TimeNs {
        self.now.load(Ordering::SeqCst)
    }
    fn sleep(&self, duration: Duration) {
        if let Some(speed) = self.speed {
            std::thread::sleep(duration.div_f64(speed));
        }
        self.advance(duration);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sim_clock_advances_on_sleep_without_waiting() {
        let c = SimClock::new(5, None);
        let t0 = Instant::now();
        c.sleep(Duration::from_secs(3600));
        assert_eq!(c.now_ns(), 5 + 3_600_000_000_000);
        assert!(t0.elapsed() < Duration::from_secs(1));
    }

    #[test]
    fn system_clocks_share_one_time_line() {
        let a = SystemClock::new();
        std::thread::sleep(Duration::from_millis(5));
        let b = SystemClock::new();
        assert!((a.now_ns() - b.now_ns()).abs() < 1_000_000);
    }

    #[test]
    fn system_clock_is_monotonic() {
        let c = SystemClock::new();
        let a = c.now_ns();
        c.sleep(Duration::from_millis(2));
        assert!(c.now_ns() >= a + 2_000_000);
    }
}
