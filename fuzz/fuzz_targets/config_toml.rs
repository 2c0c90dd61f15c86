//! The `config_toml` fuzz target: see `aap_fuzz::config_toml`.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| aap_fuzz::config_toml(data));
