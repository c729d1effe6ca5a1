//! The operator's command line, `surgnav`: offline calibration and
//! registration from files (for labs and for checking a system against
//! another), and calls to a running server's control service.

pub mod offline;
pub mod pose_file;
