//! The published framework's experiments on the synthetic headset camera.
//!
//! `surgnav-eval` runs SurgNavAR's experiments (tool-tip calibration, point-based
//! registration, ventricular catheter placement, rib-fracture incision lines) on frames
//! rendered by `surgnav-sim`, measures them with our pipeline and with the published method
//! re-implemented ([`published`]) on the same frames, and prints tables laid out as the
//! paper's, `mean (std)`, beside the paper's own figures ([`paper`]).
//!
//! - [`params`]: every parameter, with the headset error model.
//! - [`scenes`]: applications, scenes and frame instants of each experiment.
//! - [`measure`]: renders frames and measures them with each tracking variant.
//! - [`calibration`], [`registration`], [`catheter`], [`rib`]: the experiments.
//! - [`protocols`]: whole-pipeline measurements (calibration protocols, registration, TRE
//!   prediction) against their targets.
//! - [`tables`]: runs the experiments and lays out the tables; [`report`]: summaries, CSV.
//! - [`systematic`]: systematic headset errors with and without each remedy.

pub mod calibration;
pub mod catheter;
pub mod measure;
pub mod paper;
pub mod params;
pub mod protocols;
pub mod published;
pub mod registration;
pub mod report;
pub mod rib;
pub mod scenes;
pub mod surface;
pub mod systematic;
pub mod tables;

/// Why an experiment could not run (not: why a calibration or registration was refused,
/// which is a result).
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error("{0}")]
    Setup(String),
    #[error("frame {index}: {message}")]
    Frame { index: usize, message: String },
}

/// A seed for one trial from the run's seed and what identifies the trial (SplitMix64).
pub fn derive_seed(base: u64, parts: &[u64]) -> u64 {
    let mut x = base ^ 0x51A7_E5EE_D5EE_D5EE;
    for p in parts {
        x = x.wrapping_add(*p).wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = x;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        x = z ^ (z >> 31);
    }
    x
}
