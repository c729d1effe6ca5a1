//! Limits a server puts on its headsets, and the refusals when they are hit.

/// What one server accepts. Sent to each headset in its Welcome (all but
/// `max_headsets`) so a well-behaved headset never exceeds them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StreamLimits {
    /// Largest encoded CameraFrame message, bytes.
    pub max_frame_bytes: u32,
    /// Frame streams a headset may have open at once (QUIC enforces it:
    /// it is the connection's concurrent unidirectional stream limit).
    pub max_frames_in_flight: u32,
    /// Headsets connected at once, all sessions together.
    pub max_headsets: u32,
    /// Largest control message (Hello, command), bytes.
    pub max_control_message_bytes: u32,
}

impl StreamLimits {
    /// 1920x1080 RGBA raw is 8.3 MB; the default leaves room for it.
    pub const DEFAULT: StreamLimits = StreamLimits {
        max_frame_bytes: 16 * 1024 * 1024,
        max_frames_in_flight: 4,
        max_headsets: 8,
        max_control_message_bytes: 1024 * 1024,
    };

    /// Whether one more headset may join while `connected` are.
    pub fn admit_headset(&self, connected: usize) -> Result<(), LimitExceeded> {
        if connected >= self.max_headsets as usize {
            return Err(LimitExceeded::Headsets {
                limit: self.max_headsets,
            });
        }
        Ok(())
    }
}

impl Default for StreamLimits {
    fn default() -> Self {
        Self::DEFAULT
    }
}

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum LimitExceeded {
    #[error("server full: it serves at most {limit} headsets at once")]
    Headsets { limit: u32 },
    #[error("frame over the size limit: more than {limit} bytes")]
    FrameBytes { limit: u32 },
    #[error("control message over the size limit: {actual} > {limit} bytes")]
    ControlMessageBytes { actual: u64, limit: u32 },
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_headset_past_the_limit_is_refused_with_the_limit() {
        let limits = StreamLimits {
            max_headsets: 2,
            ..StreamLimits::DEFAULT
        };
        assert!(limits.admit_headset(1).is_ok());
        let refusal = limits.admit_headset(2).unwrap_err();
        assert_eq!(refusal, LimitExceeded::Headsets { limit: 2 });
        assert!(refusal.to_string().contains("at most 2 headsets"));
    }
}
