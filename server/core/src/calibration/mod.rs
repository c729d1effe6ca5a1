//! Tool calibration: where a tracked tool's tip is, and which way its shaft points, in the
//! tool's own (marker) frame.
//!
//! - [`pivot`]: tip offset from pivoting about a fixed point (least squares, 3σ rejection).
//! - [`reference_pivot`]: the pivot solved relative to a static reference seen with the tool
//!   (head-pose errors cancel), else in the world, with the frame it was solved in.
//! - [`spin`]: shaft direction from spinning the tool about its shaft in the pivot.
//! - [`calibrator`]: tip pose from a tracked calibrator hole (pose averaging).
//! - [`marker_to_marker`]: tip pose from aligning the tool with a virtual cylinder on a
//!   tracked reference body (pose averaging).
//! - [`averaging`]: the still-window pose average shared by the last two.

pub mod averaging;
pub mod calibrator;
pub mod marker_to_marker;
pub mod pivot;
pub mod reference_pivot;
pub mod spin;
