//! The `results_report` fuzz target: see `aap_fuzz::results_report`.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| aap_fuzz::results_report(data));
