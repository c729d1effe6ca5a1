//! Clock offset between a headset and the server, NTP-style.
//!
//! Each probe gives t0 (headset send), t1 (server receive), t2 (server send),
//! t3 (headset receive); offset θ = ((t1 − t0) + (t2 − t3)) / 2 and round
//! trip δ = (t3 − t0) − (t2 − t1) (RFC 5905 §8). As NTP's clock filter does,
//! the estimate is the offset of the probe with the smallest round trip in
//! a sliding window: queueing delays only lengthen a round trip, so that
//! probe is the least disturbed. Its uncertainty is bounded by δ/2 (the true
//! offset lies in θ ± δ/2 whatever the path asymmetry).
//!
//! Differs from NTP: no frequency (drift) estimation; the window is short
//! (seconds), over which a crystal's drift of ~10 ppm is ~10 µs.

use std::collections::VecDeque;

/// One NTP-style probe, all times in ns of the clock named.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ClockProbe {
    pub client_send_ns: i64,
    pub server_receive_ns: i64,
    pub server_send_ns: i64,
    pub client_receive_ns: i64,
}

impl ClockProbe {
    /// θ: server clock minus headset clock.
    pub fn offset_ns(&self) -> i64 {
        let outbound = i128::from(self.server_receive_ns) - i128::from(self.client_send_ns);
        let inbound = i128::from(self.server_send_ns) - i128::from(self.client_receive_ns);
        saturate((outbound + inbound) / 2)
    }

    /// δ: time on the network, excluding the server's turnaround.
    pub fn round_trip_ns(&self) -> i64 {
        let total = i128::from(self.client_receive_ns) - i128::from(self.client_send_ns);
        let turnaround = i128::from(self.server_send_ns) - i128::from(self.server_receive_ns);
        saturate(total - turnaround)
    }
}

fn saturate(value: i128) -> i64 {
    i64::try_from(value).unwrap_or(if value < 0 { i64::MIN } else { i64::MAX })
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct OffsetEstimate {
    /// Server clock minus headset clock.
    pub offset_ns: i64,
    /// Half the round trip of the probe used: |true offset − offset_ns| ≤ this.
    pub uncertainty_ns: i64,
    pub round_trip_ns: i64,
}

impl OffsetEstimate {
    /// A headset-clock time on the server's clock.
    pub fn server_time_ns(&self, client_time_ns: i64) -> i64 {
        client_time_ns.saturating_add(self.offset_ns)
    }
    /// A server-clock time on the headset's clock.
    pub fn client_time_ns(&self, server_time_ns: i64) -> i64 {
        server_time_ns.saturating_sub(self.offset_ns)
    }
}

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ProbeError {
    #[error("clock probe is inconsistent: round trip {round_trip_ns} ns is negative")]
    NegativeRoundTrip { round_trip_ns: i64 },
}

/// Keeps the last `window` probes.
#[derive(Debug, Clone)]
pub struct ClockOffsetEstimator {
    window: usize,
    probes: VecDeque<ClockProbe>,
}

impl ClockOffsetEstimator {
    /// Probes kept by default: at the headset's 5 probes/s, 6.4 s of history.
    pub const DEFAULT_WINDOW: usize = 32;

    pub fn new(window: usize) -> Self {
        Self {
            window: window.max(1),
            probes: VecDeque::new(),
        }
    }

    /// Adds a probe; refuses one whose times cannot be true (a pong for a
    /// ping that was never sent, a peer whose clock jumped mid-probe).
    pub fn add(&mut self, probe: ClockProbe) -> Result<(), ProbeError> {
        let round_trip_ns = probe.round_trip_ns();
        if round_trip_ns < 0 {
            return Err(ProbeError::NegativeRoundTrip { round_trip_ns });
        }
        if self.probes.len() == self.window {
            self.probes.pop_front();
        }
        self.probes.push_back(probe);
        Ok(())
    }

    pub fn estimate(&self) -> Option<OffsetEstimate> {
        let best = self.probes.iter().min_by_key(|p| p.round_trip_ns())?;
        let round_trip_ns = best.round_trip_ns();
        Some(OffsetEstimate {
            offset_ns: best.offset_ns(),
            uncertainty_ns: round_trip_ns / 2 + round_trip_ns % 2,
            round_trip_ns,
        })
    }
}

impl Default for ClockOffsetEstimator {
    fn default() -> Self {
        Self::new(Self::DEFAULT_WINDOW)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A probe through a path with the given one-way delays, with the server
    /// clock ahead by `offset_ns`.
    fn probe(t0: i64, offset_ns: i64, out_ns: i64, turnaround_ns: i64, back_ns: i64) -> ClockProbe {
        let t1 = t0 + out_ns + offset_ns;
        let t2 = t1 + turnaround_ns;
        ClockProbe {
            client_send_ns: t0,
            server_receive_ns: t1,
            server_send_ns: t2,
            client_receive_ns: t2 - offset_ns + back_ns,
        }
    }

    #[test]
    fn symmetric_path_gives_the_exact_offset() {
        let p = probe(1_000, 5_000_000_000, 300_000, 50_000, 300_000);
        assert_eq!(p.offset_ns(), 5_000_000_000);
        assert_eq!(p.round_trip_ns(), 600_000);
    }

    #[test]
    fn estimate_uses_the_least_delayed_probe_and_bounds_its_error() {
        let offset = -2_500_000_000;
        let mut estimator = ClockOffsetEstimator::new(8);
        // Queueing on the way out biases the offset; the clean probe wins.
        estimator
            .add(probe(0, offset, 9_000_000, 10_000, 200_000))
            .unwrap();
        estimator
            .add(probe(10_000_000, offset, 200_000, 10_000, 220_000))
            .unwrap();
        estimator
            .add(probe(20_000_000, offset, 200_000, 10_000, 4_000_000))
            .unwrap();
        let estimate = estimator.estimate().unwrap();
        assert_eq!(estimate.round_trip_ns, 420_000);
        assert!((estimate.offset_ns - offset).abs() <= estimate.uncertainty_ns);
        assert_eq!(estimate.offset_ns, offset - 10_000);
        assert_eq!(estimate.server_time_ns(estimate.client_time_ns(77)), 77);
    }

    #[test]
    fn old_probes_leave_the_window() {
        let mut estimator = ClockOffsetEstimator::new(2);
        estimator.add(probe(0, 100, 10, 0, 10)).unwrap();
        estimator.add(probe(100, 200, 1000, 0, 1000)).unwrap();
        estimator.add(probe(200, 300, 1000, 0, 1000)).unwrap();
        assert_eq!(estimator.estimate().unwrap().offset_ns, 200);
    }

    #[test]
    fn refuses_a_probe_with_a_negative_round_trip() {
        let mut estimator = ClockOffsetEstimator::default();
        let bad = ClockProbe {
            client_send_ns: 1_000,
            server_receive_ns: 0,
            server_send_ns: 10_000,
            client_receive_ns: 2_000,
        };
        assert!(matches!(
            estimator.add(bad),
            Err(ProbeError::NegativeRoundTrip { .. })
        ));
        assert!(estimator.estimate().is_none());
    }
}
