//! cargo fuzz target `config`: see `vsn_tests::fuzz::config`.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    let _ = vsn_tests::fuzz::config(data);
});
