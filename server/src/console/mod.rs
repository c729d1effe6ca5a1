//! The operator's console in the browser, served by the server itself over HTTPS (TLS 1.3,
//! the server's certificate) on its own address, loopback unless configured otherwise.
//!
//! - [`login`]: operator logins (name and operator token), the session cookie, CSRF and
//!   same-origin checks; pure. [`login_store`]: the logins in the state directory, so that a
//!   restart keeps them.
//! - [`view`]: the overview every page shows (sessions, headsets, bodies, the registration in
//!   force, alarms) made from the hub's domain values; pure.
//! - [`camera`]: the live camera view: a tap on each headset's processor that keeps a frame
//!   only when a viewer asks (pixels shared, never copied), and the overlay of markers, axes
//!   and tips projected into it (pure).
//! - [`scene`]: the live 3D view: the models, the plan, the captures, each headset's tools and
//!   its own place, in the patient reference's frame (pure), and the models' decimation.
//! - [`http`]: the shell: routes, the embedded page, live pushes as server-sent events, and
//!   the operator's actions, each a call of the [`crate::session::SessionHub`] the gRPC
//!   service makes too, audited under the operator's name.
//!
//! The page (`assets/`: one HTML file, one script, one stylesheet, no framework) is compiled
//! into the binary: the console needs nothing but the server.

pub mod camera;
pub mod http;
pub mod login;
pub mod login_store;
pub mod scene;
pub mod view;

pub use http::{CONTENT_SECURITY_POLICY, Console, ConsoleConfig, serve};
