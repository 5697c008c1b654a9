#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    (qphil::fuzz::target("results").unwrap().run)(data);
});
