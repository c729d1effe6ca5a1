#![no_main]

use surgnav_fuzz::untrusted::Target;

libfuzzer_sys::fuzz_target!(|data: &[u8]| surgnav_fuzz::run(Target::Dictionary, data));
