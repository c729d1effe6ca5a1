//! The pivot's tip error under head-pose jitter alone, from the simulator's truth: the pointer's
//! true pose in the camera (what an ideal tracker measures; ours gives 0.001 mm tip error on
//! ideal frames) carried into the world by the *reported* head pose, over many seeds. No
//! rendering, so hundreds of pivots take seconds.
//!
//! What it separates: the jitter model (per axis or as a 3-D magnitude; translation and
//! rotation apart), the number of frames, and head-pose smoothing (the stream read through
//! [`surgnav_core::systematic::pose_stream::PoseStream::smoothed`], one sample spacing),
//! against the same pivot solver and scene.

use nalgebra::Isometry3;
use surgnav_sim::HeadsetErrors;

use super::bench::{self, Activity};
use super::experiments::{self, pivot_outcome};

/// One jitter variant.
#[derive(Debug, Clone)]
pub struct Variant {
    pub label: &'static str,
    pub errors: HeadsetErrors,
    /// Head poses read smoothed (one sample spacing).
    pub smoothing: bool,
}

/// The variants measured: the bench's model (σ per axis), its parts, the same figures read as
/// 3-D RMS magnitudes (σ per axis / √3), and the bench's model with smoothing.
pub fn variants() -> Vec<Variant> {
    let j = |mm: f64, deg: f64| HeadsetErrors {
        slam_jitter_mm: mm,
        slam_jitter_deg: deg,
        ..HeadsetErrors::default()
    };
    let r3 = 3f64.sqrt();
    vec![
        Variant {
            label: "0.5 mm / 0.1° per axis (the bench's model)",
            errors: j(0.5, 0.1),
            smoothing: false,
        },
        Variant {
            label: "0.5 mm per axis, no rotation",
            errors: j(0.5, 0.0),
            smoothing: false,
        },
        Variant {
            label: "0.1° per axis, no translation",
            errors: j(0.0, 0.1),
            smoothing: false,
        },
        Variant {
            label: "0.5 mm / 0.1° as 3-D RMS (per axis / √3)",
            errors: j(0.5 / r3, 0.1 / r3),
            smoothing: false,
        },
        Variant {
            label: "0.5 mm / 0.1° per axis, head poses smoothed",
            errors: j(0.5, 0.1),
            smoothing: true,
        },
    ]
}

/// Tip error and residual statistics of one variant and frame count over seeds.
#[derive(Debug, Clone)]
pub struct JitterRow {
    pub label: &'static str,
    pub frames: usize,
    pub seeds: usize,
    pub mean_tip_error_mm: f64,
    pub rms_tip_error_mm: f64,
    pub mean_residual_mm: f64,
    /// Mean frames kept by the pivot solver's outlier rejection.
    pub mean_frames_used: f64,
}

/// World poses of the pointer in an ideally tracked pivot under `variant`.
pub fn ideal_pivot_poses(
    seed: u64,
    frames: usize,
    variant: &Variant,
) -> anyhow::Result<Vec<Isometry3<f64>>> {
    let sim = bench::simulator(Activity::Pivot, seed, frames, variant.errors.clone())?;
    let reported = bench::reported(Activity::Pivot, seed, frames, variant.errors.clone())?;
    let heads = experiments::head_poses(&reported, None, variant.smoothing)?;
    (0..frames)
        .map(|i| {
            let t = sim.timestamp_ns(i);
            let hmd_from_pointer = sim
                .true_hmd_from_body(0, t)
                .ok_or_else(|| anyhow::anyhow!("the pivot scene has no pointer"))?;
            Ok(heads[i] * sim.true_hmd_from_camera(t).inverse() * hmd_from_pointer)
        })
        .collect()
}

/// Every variant at every frame count over `seeds` seeds (1, 2, …).
pub fn jitter_study(seeds: u64, frame_counts: &[usize]) -> anyhow::Result<Vec<JitterRow>> {
    let mut rows = Vec::new();
    for variant in variants() {
        for &frames in frame_counts {
            let (mut sum, mut sum_sq, mut residual, mut used) = (0.0, 0.0, 0.0, 0.0);
            for seed in 1..=seeds {
                let poses = ideal_pivot_poses(seed, frames, &variant)?;
                let o = pivot_outcome(variant.label, &poses)?;
                sum += o.tip_error_mm;
                sum_sq += o.tip_error_mm * o.tip_error_mm;
                residual += o.rms_residual_mm;
                used += o.frames_used as f64;
            }
            let n = seeds.max(1) as f64;
            rows.push(JitterRow {
                label: variant.label,
                frames,
                seeds: seeds as usize,
                mean_tip_error_mm: sum / n,
                rms_tip_error_mm: (sum_sq / n).sqrt(),
                mean_residual_mm: residual / n,
                mean_frames_used: used / n,
            });
        }
    }
    Ok(rows)
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic
    use super::*;

    #[test]
    fn jitter_floor_falls_with_frames_and_smoothing_does_not_lower_it() {
        let rows = jitter_study(6, &[60, 240]).unwrap();
        let get = |label_start: &str, frames: usize| {
            rows.iter()
                .find(|r| r.label.starts_with(label_start) && r.frames == frames)
                .unwrap()
                .clone()
        };
        let model = "0.5 mm / 0.1° per axis (";
        let smoothed = "0.5 mm / 0.1° per axis, head poses smoothed";
        // Four times the frames: about half the error (random, averages as 1/√N).
        assert!(get(model, 240).mean_tip_error_mm < 0.75 * get(model, 60).mean_tip_error_mm);
        // Smoothing halves the residual (white jitter over a few frames) but the pivot's error
        // lives at the slow pivoting frequencies, which smoothing keeps.
        let (raw, smooth) = (get(model, 240), get(smoothed, 240));
        assert!(smooth.mean_residual_mm < 0.7 * raw.mean_residual_mm);
        assert!(smooth.mean_tip_error_mm > 0.8 * raw.mean_tip_error_mm);
    }
}
