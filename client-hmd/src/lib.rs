//! Headset thin client. See ARCHITECTURE.md.
