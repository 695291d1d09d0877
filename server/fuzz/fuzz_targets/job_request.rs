//! Any job request's settings and confidence (prost bytes) through the request validation:
//! refused with a named field, or turned into settings that are inside every bound and
//! whose memory estimate is finite (no overflow, no panic).
#![no_main]
use ciql_server::api::convert;
use ciql_server::learn::objectives::Algorithm;
use libfuzzer_sys::fuzz_target;
use prost::Message as _;

fuzz_target!(|bytes: &[u8]| {
    let Ok(r) = ciql_proto::v1::CreateJobRequest::decode(bytes) else { return };
    let algorithm = Algorithm::parse(&r.algorithm).unwrap_or(Algorithm::CiqlA);
    let confidence = match convert::confidence_from_pb(r.confidence.as_ref(), "confidence") {
        Ok(c) => c,
        Err(ciql_server::error::Error::InvalidArgument { field, .. }) => return assert!(field.starts_with("confidence."), "{field}"),
        Err(other) => panic!("unexpected error kind: {other:?}"),
    };
    let settings = r.settings.unwrap_or_default();
    let seed = r.seeds.first().copied().unwrap_or(0);
    match convert::train_config(algorithm, &settings, confidence, seed) {
        Ok((config, report_every)) => {
            config.validate().expect("accepted settings validate again");
            assert!(report_every >= 1);
            let bytes = config.estimated_memory_bytes(50, 7, 1_000_000);
            assert!(bytes > 0 && bytes < u64::MAX / 2, "{bytes}");
        }
        Err(ciql_server::error::Error::InvalidArgument { field, .. }) => assert!(field.starts_with("settings."), "{field}"),
        Err(other) => panic!("unexpected error kind: {other:?}"),
    }
});
