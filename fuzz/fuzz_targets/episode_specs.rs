//! The `episode_specs` fuzz target: see `aap_fuzz::episode_specs`.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| aap_fuzz::episode_specs(data));
