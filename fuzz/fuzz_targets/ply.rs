#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    let _ = edam::fuzzing::ply(data);
});
