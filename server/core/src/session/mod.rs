//! What a navigation session keeps and how its steps progress, as plain
//! data: the shells' session state machine produces these, `surgnav-proto`
//! converts them to the wire, the session file stores them.

mod device;
mod record;
mod request;
mod step;

pub use device::*;
pub use record::*;
pub use request::*;
pub use step::*;
