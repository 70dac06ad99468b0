//! cargo fuzz target `checkpoint`: see `vsn_tests::fuzz::checkpoint_bytes`.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    let _ = vsn_tests::fuzz::checkpoint_bytes(data);
});
