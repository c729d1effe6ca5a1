//! libFuzzer entry points over `surgnav_tests::untrusted`, the one list of decoders of
//! outside bytes that the ordinary test suite also runs (over seeds and their mutations).
//! Built by `cargo +nightly fuzz build`; see `fuzz/README.md`.

#[path = "../../tests/src/untrusted.rs"]
pub mod untrusted;

use std::sync::OnceLock;

/// Runs `target` on one input, in a scratch folder kept for the process's lifetime.
pub fn run(target: untrusted::Target, data: &[u8]) {
    static SCRATCH: OnceLock<tempfile::TempDir> = OnceLock::new();
    let scratch = SCRATCH.get_or_init(|| tempfile::tempdir().expect("a scratch folder"));
    target.run(data, scratch.path());
}
