//! Per-body tracking state machine.
//!
//! A body observed in a frame is *tracked*. Not observed, its last pose in
//! the headset's world is held — *extended* — for as long as its policy
//! allows: the headset's own SLAM keeps world coordinates stable while the
//! marker is out of view, so a held world pose stays meaningful (it is the
//! camera-relative pose that would go stale). Past that, or under a `Drop`
//! policy, it is *lost* and carries no pose.
//!
//! Time is the capture time of the frame being answered (ns, headset clock),
//! passed in; nothing here reads a clock.

use nalgebra::Isometry3;

use crate::update::{PoseQuality, TrackingState};

const NS_PER_S: f64 = 1e9;

/// What to do with a body's pose while none of its markers is seen.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ExtendedTrackingPolicy {
    /// Hold the last world pose indefinitely (e.g. a patient reference).
    Hold,
    /// Hold it for at most `duration_s`, then report lost (e.g. a moving tool).
    HoldFor { duration_s: f64 },
    /// Report lost as soon as the body is not seen.
    Drop,
}

/// One body's state as of the last frame it was given.
#[derive(Debug, Clone, PartialEq)]
pub struct BodyTrack {
    policy: ExtendedTrackingPolicy,
    last_seen: Option<Sighting>,
}

#[derive(Debug, Clone, Copy, PartialEq)]
struct Sighting {
    capture_time_ns: i64,
    hmd_from_body: Isometry3<f64>,
    quality: PoseQuality,
}

/// The outcome of one frame for one body.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BodyEstimate {
    pub state: TrackingState,
    /// `None` exactly when the state is lost.
    pub hmd_from_body: Option<Isometry3<f64>>,
    /// Quality of the observation the pose comes from (the held one while
    /// extended).
    pub quality: PoseQuality,
}

impl BodyTrack {
    pub fn new(policy: ExtendedTrackingPolicy) -> Self {
        Self {
            policy,
            last_seen: None,
        }
    }

    /// Advances the body to the frame captured at `capture_time_ns`, with
    /// its pose in that frame if it was observed.
    ///
    /// Frames are expected in capture order (the streaming shell drops older
    /// frames: latest wins). A frame older than the last sighting does not
    /// rewind the state: its age counts as zero.
    pub fn advance(
        &mut self,
        capture_time_ns: i64,
        observation: Option<(Isometry3<f64>, PoseQuality)>,
    ) -> BodyEstimate {
        if let Some((hmd_from_body, quality)) = observation {
            self.last_seen = Some(Sighting {
                capture_time_ns,
                hmd_from_body,
                quality,
            });
            return BodyEstimate {
                state: TrackingState::Tracked,
                hmd_from_body: Some(hmd_from_body),
                quality,
            };
        }
        let Some(seen) = self.last_seen else {
            return BodyEstimate {
                state: TrackingState::Lost {
                    age_s: f64::INFINITY,
                },
                hmd_from_body: None,
                quality: PoseQuality::default(),
            };
        };
        let age_s = (capture_time_ns.saturating_sub(seen.capture_time_ns)).max(0) as f64 / NS_PER_S;
        let held = match self.policy {
            ExtendedTrackingPolicy::Hold => true,
            ExtendedTrackingPolicy::HoldFor { duration_s } => age_s <= duration_s,
            ExtendedTrackingPolicy::Drop => false,
        };
        if held {
            BodyEstimate {
                state: TrackingState::Extended { age_s },
                hmd_from_body: Some(seen.hmd_from_body),
                quality: seen.quality,
            }
        } else {
            BodyEstimate {
                state: TrackingState::Lost { age_s },
                hmd_from_body: None,
                quality: PoseQuality::default(),
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    const MS: i64 = 1_000_000;

    fn seen(x_mm: f64) -> Option<(Isometry3<f64>, PoseQuality)> {
        Some((
            Isometry3::translation(x_mm, 0.0, 500.0),
            PoseQuality {
                reprojection_rms_px: 0.1,
                markers_used: 1,
                corners_used: 4,
                ..PoseQuality::default()
            },
        ))
    }

    fn check(policy: ExtendedTrackingPolicy, frames: &[(i64, bool)], expected: &[TrackingState]) {
        let mut track = BodyTrack::new(policy);
        let states: Vec<TrackingState> = frames
            .iter()
            .enumerate()
            .map(|(i, &(t, visible))| {
                let estimate = track.advance(t, visible.then(|| seen(i as f64)).flatten());
                assert_eq!(
                    estimate.hmd_from_body.is_none(),
                    matches!(estimate.state, TrackingState::Lost { .. }),
                    "a pose exactly when not lost"
                );
                estimate.state
            })
            .collect();
        assert_eq!(states, expected);
    }

    #[test]
    fn never_seen_body_is_lost_forever() {
        check(
            ExtendedTrackingPolicy::Hold,
            &[(0, false)],
            &[TrackingState::Lost {
                age_s: f64::INFINITY,
            }],
        );
    }

    #[test]
    fn hold_policy_extends_indefinitely_with_growing_age() {
        check(
            ExtendedTrackingPolicy::Hold,
            &[
                (0, true),
                (500 * MS, false),
                (60_000 * MS, false),
                (60_100 * MS, true),
            ],
            &[
                TrackingState::Tracked,
                TrackingState::Extended { age_s: 0.5 },
                TrackingState::Extended { age_s: 60.0 },
                TrackingState::Tracked,
            ],
        );
    }

    #[test]
    fn hold_for_policy_turns_lost_after_its_duration() {
        check(
            ExtendedTrackingPolicy::HoldFor { duration_s: 0.5 },
            &[
                (0, true),
                (400 * MS, false),
                (500 * MS, false),
                (501 * MS, false),
            ],
            &[
                TrackingState::Tracked,
                TrackingState::Extended { age_s: 0.4 },
                TrackingState::Extended { age_s: 0.5 },
                TrackingState::Lost { age_s: 0.501 },
            ],
        );
    }

    #[test]
    fn drop_policy_is_lost_as_soon_as_unseen() {
        check(
            ExtendedTrackingPolicy::Drop,
            &[(0, true), (33 * MS, false)],
            &[TrackingState::Tracked, TrackingState::Lost { age_s: 0.033 }],
        );
    }

    #[test]
    fn extended_state_holds_the_last_world_pose_and_its_quality() {
        let mut track = BodyTrack::new(ExtendedTrackingPolicy::Hold);
        track.advance(0, seen(1.0));
        track.advance(10 * MS, seen(2.0));
        let held = track.advance(20 * MS, None);
        assert_eq!(
            held.hmd_from_body.map(|p| p.translation.vector),
            Some(Vector3::new(2.0, 0.0, 500.0))
        );
        assert_eq!(held.quality.corners_used, 4);
    }

    #[test]
    fn an_older_frame_does_not_rewind_the_age() {
        let mut track = BodyTrack::new(ExtendedTrackingPolicy::Hold);
        track.advance(100 * MS, seen(0.0));
        let estimate = track.advance(50 * MS, None);
        assert_eq!(estimate.state, TrackingState::Extended { age_s: 0.0 });
    }
}
