//! Plausibility of what a headset reports: camera poses and intrinsics. (The application
//! file's marker edges and model extents are bounded where the file is read, by
//! surgnav-config, for the same reason.)
//!
//! Units are a convention of names (`_mm`, `_px`), and a value in the wrong unit is still a
//! finite, well-formed number: a headset that sends metres would produce an overlay off by a
//! factor of a thousand that nothing else refuses. These checks bound each quantity by what is physically possible for a head-worn or desk
//! camera in an operating room, far enough from any real value that they never refuse one,
//! close enough to catch a wrong unit. Each refusal says what looked wrong and the likely cause.

use std::collections::VecDeque;

use nalgebra::Isometry3;

use crate::camera::Intrinsics;
use crate::geometry::rotation_angle_between_deg;

/// Largest camera distance from the headset world's origin: no operating room is 100 m
/// across, while micrometres (or a pose in some other scale) reach it at once.
pub const MAX_HMD_TRANSLATION_MM: f64 = 100_000.0;

/// Field of view a real camera may have, either axis: a 5° lens would need a telephoto
/// setup, beyond 175° the pinhole model does not hold. A focal length given in the wrong unit
/// (mm of the sensor instead of pixels, or for another resolution) lands outside.
pub const FIELD_OF_VIEW_DEG: (f64, f64) = (5.0, 175.0);

/// Largest ratio between fx and fy: real pixels are square to a few percent; a ratio of 2
/// means the two focal lengths belong to different resolutions.
pub const MAX_FOCAL_RATIO: f64 = 2.0;

/// Head rotation that must come with camera translation. A head turns about the neck, and the
/// camera sits a lever arm (≥ 50 mm on every headset) in front of that axis, so turning by
/// this much moves the camera by tens of millimetres. Camera poses that turn this far and
/// move less than [`UNITS_MIN_TRANSLATION_MM`] are in metres.
pub const UNITS_ROTATION_DEG: f64 = 30.0;

/// See [`UNITS_ROTATION_DEG`]: a 50 mm lever turned by 30° moves the camera by 26 mm; in
/// metres that is 0.026, far below this.
pub const UNITS_MIN_TRANSLATION_MM: f64 = 2.0;

/// A value that cannot be what its name says.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Implausible {
    #[error(
        "camera is {distance_mm:.0} mm from the world origin, more than {max_mm:.0} mm: the pose is not in millimetres"
    )]
    CameraTooFar { distance_mm: f64, max_mm: f64 },
    #[error(
        "{axis} field of view {fov_deg:.1}° outside {min_deg}°..{max_deg}° (focal {focal_px:.1} px for {size_px} px): the focal length is not in pixels of this resolution"
    )]
    FieldOfView {
        axis: &'static str,
        fov_deg: f64,
        focal_px: f64,
        size_px: u32,
        min_deg: f64,
        max_deg: f64,
    },
    #[error(
        "fx {fx_px:.1} px and fy {fy_px:.1} px differ by more than a factor {max_ratio}: they belong to different resolutions"
    )]
    FocalRatio {
        fx_px: f64,
        fy_px: f64,
        max_ratio: f64,
    },
    #[error(
        "the camera turned {rotation_deg:.0}° while moving only {translation_mm:.3} mm: a head-worn camera moves tens of mm when it turns, so its poses are in metres, not millimetres"
    )]
    CameraPosesInMetres {
        rotation_deg: f64,
        translation_mm: f64,
    },
}

/// A camera pose in the headset's world (`hmd_from_camera`, mm).
pub fn hmd_from_camera(hmd_from_camera: &Isometry3<f64>) -> Result<(), Implausible> {
    let distance_mm = hmd_from_camera.translation.vector.norm();
    if distance_mm > MAX_HMD_TRANSLATION_MM {
        return Err(Implausible::CameraTooFar {
            distance_mm,
            max_mm: MAX_HMD_TRANSLATION_MM,
        });
    }
    Ok(())
}

/// A camera's intrinsics: fields of view and pixel aspect.
pub fn intrinsics(k: &Intrinsics) -> Result<(), Implausible> {
    let [fx_px, fy_px] = k.focal_px();
    for (axis, focal_px, size_px) in [
        ("horizontal", fx_px, k.width_px()),
        ("vertical", fy_px, k.height_px()),
    ] {
        let fov_deg = 2.0 * (f64::from(size_px) / (2.0 * focal_px)).atan().to_degrees();
        let (min_deg, max_deg) = FIELD_OF_VIEW_DEG;
        if !(min_deg..=max_deg).contains(&fov_deg) {
            return Err(Implausible::FieldOfView {
                axis,
                fov_deg,
                focal_px,
                size_px,
                min_deg,
                max_deg,
            });
        }
    }
    let ratio = fx_px.max(fy_px) / fx_px.min(fy_px);
    if ratio > MAX_FOCAL_RATIO {
        return Err(Implausible::FocalRatio {
            fx_px,
            fy_px,
            max_ratio: MAX_FOCAL_RATIO,
        });
    }
    Ok(())
}

/// Watches one camera's stream of poses for the signature of metres: turning without moving.
///
/// Keeps the poses of the last [`UnitsWatch::WINDOW_NS`]; whenever two of them are
/// [`UNITS_ROTATION_DEG`] apart in rotation while every pose of the window lies within
/// [`UNITS_MIN_TRANSLATION_MM`] of the first, the stream is in metres. A camera that does not
/// turn (a webcam on a stand) is never judged: it gives no evidence either way.
///
/// The verdict stands for the rest of the stream: a headset that sends metres does so by a
/// software fault that a later, smaller motion would not disprove, so every later pose is
/// refused with the same reason until the headset starts a new stream.
#[derive(Debug, Clone, Default)]
pub struct UnitsWatch {
    poses: VecDeque<(i64, Isometry3<f64>)>,
    verdict: Option<Implausible>,
}

impl UnitsWatch {
    /// How far back the watch looks (ns): a head turns 30° in well under this.
    pub const WINDOW_NS: i64 = 5_000_000_000;

    pub fn new() -> Self {
        Self::default()
    }

    /// Adds the pose of a frame captured at `capture_time_ns`. Frames out of order are judged
    /// with the window as it is.
    pub fn observe(
        &mut self,
        capture_time_ns: i64,
        hmd_from_camera: &Isometry3<f64>,
    ) -> Result<(), Implausible> {
        if let Some(verdict) = &self.verdict {
            return Err(verdict.clone());
        }
        while self
            .poses
            .front()
            .is_some_and(|&(t, _)| capture_time_ns.saturating_sub(t) > Self::WINDOW_NS)
        {
            self.poses.pop_front();
        }
        self.poses.push_back((capture_time_ns, *hmd_from_camera));
        let Some((_, first)) = self.poses.front() else {
            return Ok(());
        };
        let mut translation_mm: f64 = 0.0;
        let mut rotation_deg: f64 = 0.0;
        for (_, pose) in &self.poses {
            translation_mm =
                translation_mm.max((pose.translation.vector - first.translation.vector).norm());
            if translation_mm > UNITS_MIN_TRANSLATION_MM {
                return Ok(());
            }
            rotation_deg =
                rotation_deg.max(rotation_angle_between_deg(&first.rotation, &pose.rotation));
        }
        if rotation_deg >= UNITS_ROTATION_DEG {
            self.poses.clear();
            let verdict = Implausible::CameraPosesInMetres {
                rotation_deg,
                translation_mm,
            };
            self.verdict = Some(verdict.clone());
            return Err(verdict);
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use nalgebra::{Translation3, UnitQuaternion, Vector3};

    use super::*;
    use crate::camera::Distortion;

    /// A head turning about the neck: the camera 80 mm in front of the axis, 1.6 m up.
    fn head_turned(yaw_deg: f64, scale: f64) -> Isometry3<f64> {
        let neck = Isometry3::from_parts(
            Translation3::new(0.0, 1600.0 * scale, 0.0),
            UnitQuaternion::from_axis_angle(&Vector3::y_axis(), yaw_deg.to_radians()),
        );
        neck * Isometry3::translation(0.0, 0.0, -80.0 * scale)
    }

    fn watch_turn(scale: f64) -> Result<(), Implausible> {
        watch_turn_with(&mut UnitsWatch::new(), scale)
    }

    /// 40° in 1.3 s at 30 fps.
    fn watch_turn_with(watch: &mut UnitsWatch, scale: f64) -> Result<(), Implausible> {
        (0..=40).try_for_each(|i| {
            let t_ns = i64::from(i) * 33_000_000;
            watch.observe(t_ns, &head_turned(f64::from(i), scale))
        })
    }

    #[test]
    fn a_head_turning_in_millimetres_is_plausible() {
        assert_eq!(watch_turn(1.0), Ok(()));
    }

    #[test]
    fn a_head_turning_in_metres_is_refused_as_metres() {
        match watch_turn(0.001) {
            Err(Implausible::CameraPosesInMetres { rotation_deg, .. }) => {
                assert!(rotation_deg >= UNITS_ROTATION_DEG);
            }
            other => panic!("expected metres, got {other:?}"),
        }
    }

    #[test]
    fn a_stream_judged_in_metres_stays_refused() {
        let mut watch = UnitsWatch::new();
        assert!(watch_turn_with(&mut watch, 0.001).is_err());
        assert!(matches!(
            watch.observe(10_000_000_000, &head_turned(0.0, 1.0)),
            Err(Implausible::CameraPosesInMetres { .. })
        ));
    }

    #[test]
    fn a_still_camera_is_never_judged() {
        let mut watch = UnitsWatch::new();
        for i in 0..300 {
            assert_eq!(
                watch.observe(i * 33_000_000, &Isometry3::translation(0.1, 0.2, 0.3)),
                Ok(())
            );
        }
    }

    #[test]
    fn a_turn_spread_beyond_the_window_is_not_judged() {
        let mut watch = UnitsWatch::new();
        for i in 0..40 {
            // 1° per 0.5 s: 30° takes 15 s, three windows.
            let t_ns = i64::from(i) * 500_000_000;
            assert_eq!(
                watch.observe(t_ns, &head_turned(f64::from(i), 0.001)),
                Ok(())
            );
        }
    }

    #[test]
    fn a_camera_beyond_a_hundred_metres_is_refused() {
        assert_eq!(
            hmd_from_camera(&Isometry3::translation(0.0, 1_500.0, -300.0)),
            Ok(())
        );
        assert!(matches!(
            hmd_from_camera(&Isometry3::translation(0.0, 1.5e6, 0.0)),
            Err(Implausible::CameraTooFar { .. })
        ));
    }

    fn camera(width_px: u32, height_px: u32, fx_px: f64, fy_px: f64) -> Intrinsics {
        let centre = [f64::from(width_px) / 2.0, f64::from(height_px) / 2.0];
        Intrinsics::new(
            width_px,
            height_px,
            [fx_px, fy_px],
            centre,
            Distortion::None,
        )
        .expect("valid intrinsics")
    }

    #[test]
    fn real_cameras_are_plausible() {
        // HoloLens 2 PV at 1280x720 (~64° hfov), a 1080p webcam, a fisheye-ish 150°.
        for k in [
            camera(1280, 720, 1000.0, 1000.0),
            camera(1920, 1080, 1400.0, 1400.0),
            camera(640, 480, 86.0, 86.0),
        ] {
            assert_eq!(intrinsics(&k), Ok(()), "{k:?}");
        }
    }

    #[test]
    fn a_focal_length_not_in_pixels_of_this_resolution_is_refused() {
        // A 4 mm lens given in mm, and a focal length for 4K applied at 320x240.
        for k in [
            camera(1280, 720, 4.0, 4.0),
            camera(320, 240, 12_000.0, 12_000.0),
        ] {
            assert!(
                matches!(intrinsics(&k), Err(Implausible::FieldOfView { .. })),
                "{k:?}"
            );
        }
        assert!(matches!(
            intrinsics(&camera(1280, 720, 1000.0, 2500.0)),
            Err(Implausible::FocalRatio { .. })
        ));
    }
}
