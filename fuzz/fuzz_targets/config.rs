//! A config file and its `--set` overrides: see [`so2_madt_fuzz::config`].

#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| so2_madt_fuzz::config(data));
