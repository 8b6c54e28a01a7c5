//! A dataset directory as `pretrain` opens it: see [`so2_madt_fuzz::dataset`].

#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| so2_madt_fuzz::dataset(data));
