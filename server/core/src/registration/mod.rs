//! Registration of the preoperative model (image space) to the patient.
//!
//! - [`capture`]: one landmark capture = the mean pointer-tip position over a still window.
//! - [`paired_point`]: rigid paired-point registration (Arun/Umeyama) with FRE, leave-one-out
//!   error and outlier flags.
//! - [`fle_tre`]: predicted TRE: Fitzpatrick, West & Maurer 1998 (isotropic FLE from FRE) and
//!   the first-order prediction for per-fiducial, anisotropic and shared FLE (Danilchenko &
//!   Fitzpatrick 2011).
//! - [`surface`]: surface registration: robust point-to-plane ICP of traced skin points against
//!   the model mesh, with its conditioning (which directions the surface does not fix).
//! - [`fle_model`]: each capture's FLE covariance from the tracker's pose covariances and the
//!   session's shared error sources (focal length, tip offset).

pub mod capture;
pub mod fle_model;
pub mod fle_tre;
pub mod paired_point;
pub mod surface;
