//! Registration of the preoperative model (image space) to the patient.
//!
//! - [`capture`]: one landmark capture = the mean pointer-tip position over a still window.
//! - [`paired_point`]: rigid paired-point registration (Arun/Umeyama) with FRE, leave-one-out
//!   error and outlier flags.
//! - [`fle_tre`]: Fitzpatrick's expected-TRE prediction from the fiducial configuration.

pub mod capture;
pub mod fle_tre;
pub mod paired_point;
