//! Edge server library. See ARCHITECTURE.md.
