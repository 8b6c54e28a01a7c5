//! A checkpoint directory as the commands load it: see [`so2_madt_fuzz::checkpoint`].

#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| so2_madt_fuzz::checkpoint(data));
