//! The `gltf_load` fuzz target: see `aap_fuzz::gltf_load`.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| aap_fuzz::gltf_load(data));
