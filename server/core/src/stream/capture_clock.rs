//! Whether a frame's capture time can be true: judged against when the frame arrived.
//!
//! A headset stamps each frame on its own clock, so the server cannot compare a capture time
//! with its own time directly; but for one connection, *arrival − capture* is the clock offset
//! plus the transport delay, and stays within a fraction of a second of its first value. A
//! frame stamped far off that (`i64::MAX`, or a clock that restarted lower) would otherwise be
//! taken as the newest sample of the device's pose stream and ages, and refuse every true one
//! after it. Such a frame is refused, with how far its clock jumped, and the next frame starts
//! the connection's time base again: a headset whose clock was set once goes on streaming.

/// How far *arrival − capture* may move from its value on the connection's first frame:
/// queueing and a slow network add at most a few seconds; a clock restart or a bad stamp is
/// minutes to centuries.
pub const MAX_CLOCK_JUMP_NS: i64 = 30_000_000_000;

/// A capture time that cannot be true.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum CaptureTimeError {
    #[error("capture_time_ns {capture_time_ns} is not a time (must be positive)")]
    NotPositive { capture_time_ns: i64 },
    /// `jump_ns`: how far the headset's clock moved against the server's (negative: back).
    #[error(
        "the headset's clock jumped by {jump_s:.1} s (more than {max_s} s) since this connection's first frame: this frame is refused, the next one starts the time base again",
        jump_s = *jump_ns as f64 * 1e-9,
        max_s = MAX_CLOCK_JUMP_NS / 1_000_000_000
    )]
    ClockJumped { jump_ns: i128 },
}

/// One connection's time base: *arrival − capture* of its first frame.
#[derive(Debug, Clone, Default)]
pub struct CaptureClock {
    arrival_minus_capture_ns: Option<i128>,
}

impl CaptureClock {
    pub fn new() -> Self {
        Self::default()
    }

    /// Judges a frame captured at `capture_time_ns` (headset clock) that arrived at
    /// `received_ns` (server clock). Wide arithmetic: no stamp can overflow it.
    pub fn check(
        &mut self,
        capture_time_ns: i64,
        received_ns: i64,
    ) -> Result<(), CaptureTimeError> {
        if capture_time_ns <= 0 {
            return Err(CaptureTimeError::NotPositive { capture_time_ns });
        }
        let offset_ns = i128::from(received_ns) - i128::from(capture_time_ns);
        match self.arrival_minus_capture_ns {
            None => {
                self.arrival_minus_capture_ns = Some(offset_ns);
                Ok(())
            }
            Some(base_ns) => {
                // How far the headset's clock moved against the server's; negative: back.
                let jump_ns = base_ns - offset_ns;
                if jump_ns.abs() > i128::from(MAX_CLOCK_JUMP_NS) {
                    self.arrival_minus_capture_ns = None;
                    return Err(CaptureTimeError::ClockJumped { jump_ns });
                }
                Ok(())
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const S: i64 = 1_000_000_000;

    #[test]
    fn a_steady_clock_with_network_jitter_passes() {
        let mut clock = CaptureClock::new();
        // Headset clock 1000 s behind the server's, delays from 5 ms to 3 s.
        for (i, delay_ns) in [5_000_000, 80_000_000, 3 * S, 20_000_000]
            .iter()
            .enumerate()
        {
            let capture_ns = 1_000 * S + i as i64 * S / 30;
            assert_eq!(
                clock.check(capture_ns, capture_ns + 1_000 * S + delay_ns),
                Ok(())
            );
        }
    }

    #[test]
    fn a_stamp_far_in_the_future_is_refused_and_the_stream_goes_on() {
        let mut clock = CaptureClock::new();
        assert_eq!(clock.check(10 * S, 10 * S), Ok(()));
        assert!(matches!(
            clock.check(i64::MAX, 11 * S),
            Err(CaptureTimeError::ClockJumped { jump_ns }) if jump_ns > 0
        ));
        // The next frame starts the time base again.
        assert_eq!(clock.check(12 * S, 12 * S), Ok(()));
        assert_eq!(clock.check(13 * S, 13 * S), Ok(()));
    }

    #[test]
    fn a_clock_that_restarts_lower_is_refused_once_then_followed() {
        let mut clock = CaptureClock::new();
        assert_eq!(clock.check(5_000 * S, 100 * S), Ok(()));
        let refused = clock.check(2 * S, 101 * S);
        assert!(
            matches!(refused, Err(CaptureTimeError::ClockJumped { jump_ns }) if jump_ns < 0),
            "{refused:?}"
        );
        assert!(refused.unwrap_err().to_string().contains("jumped by -"));
        assert_eq!(clock.check(3 * S, 102 * S), Ok(()));
    }

    #[test]
    fn zero_and_negative_stamps_are_not_times() {
        let mut clock = CaptureClock::new();
        for stamp in [0, -1, i64::MIN] {
            assert_eq!(
                clock.check(stamp, 5 * S),
                Err(CaptureTimeError::NotPositive {
                    capture_time_ns: stamp
                })
            );
        }
    }
}
