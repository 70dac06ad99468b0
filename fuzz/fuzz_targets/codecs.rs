//! cargo fuzz target `codecs`: see `vsn_tests::fuzz::codecs`.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    let _ = vsn_tests::fuzz::codecs(data);
});
