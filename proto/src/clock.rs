//! The protocol's time base: capture times, server receive and send times and clock probes are
//! nanoseconds on a monotonic clock that reads like Unix time. Each process has one
//! [`UnixClock`], started at its wall-clock time and advanced by the monotonic clock from there,
//! so it never jumps when the wall clock is set; headset and server clocks are related by the
//! offset estimated over clock probes (`surgnav_core::stream::clock`).

use std::time::{Instant, SystemTime, UNIX_EPOCH};

/// A monotonic clock in ns that reads like Unix time. `Copy`: every copy reads the same time.
#[derive(Debug, Clone, Copy)]
pub struct UnixClock {
    base: Instant,
    base_ns: i64,
}

impl UnixClock {
    /// Starts at the wall-clock time now (0 if the wall clock is before 1970).
    pub fn new() -> Self {
        let base_ns = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .map(|d| i64::try_from(d.as_nanos()).unwrap_or(i64::MAX))
            .unwrap_or(0);
        Self {
            base: Instant::now(),
            base_ns,
        }
    }

    pub fn now_ns(&self) -> i64 {
        let elapsed = i64::try_from(self.base.elapsed().as_nanos()).unwrap_or(i64::MAX);
        self.base_ns.saturating_add(elapsed)
    }
}

impl Default for UnixClock {
    fn default() -> Self {
        Self::new()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn copies_read_one_time_that_never_goes_back_and_reads_like_unix_time() {
        let clock = UnixClock::new();
        let copy = clock;
        let a = clock.now_ns();
        let b = copy.now_ns();
        let c = clock.now_ns();
        assert!(a <= b && b <= c);
        // After 2020-01-01 and before 2100-01-01.
        assert!(a > 1_577_836_800_000_000_000 && a < 4_102_444_800_000_000_000);
    }
}
