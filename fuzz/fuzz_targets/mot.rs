//! cargo fuzz target `mot`: see `vsn_tests::fuzz::mot`.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    let _ = vsn_tests::fuzz::mot(data);
});
