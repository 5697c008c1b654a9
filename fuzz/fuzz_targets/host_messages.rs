#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    (qphil::fuzz::target("host_messages").unwrap().run)(data);
});
