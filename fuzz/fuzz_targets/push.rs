//! cargo fuzz target `push`: see `vsn_tests::fuzz::push`.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    let _ = vsn_tests::fuzz::push(data);
});
