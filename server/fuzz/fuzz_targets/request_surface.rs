//! Any bytes as any method's request message (the first byte picks the method), through
//! decoding and every check its handler makes before the store: accepted, or refused with
//! a caller's code (never INTERNAL, never a panic) and a message a client accepts (well
//! under the 8 KB that clients take for a status trailer).
#![no_main]
use ciql_server::api::surface;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|bytes: &[u8]| {
    let Some((&method, body)) = bytes.split_first() else { return };
    if let Err(status) = surface::check(method as usize, body) {
        assert!(
            surface::CALLER_CODES.contains(&status.code()),
            "{}: {:?} {}",
            surface::METHODS[method as usize % surface::METHODS.len()],
            status.code(),
            status.message()
        );
        assert!(status.message().len() <= ciql_server::error::MAX_MESSAGE_BYTES, "{}", status.message().len());
    }
});
