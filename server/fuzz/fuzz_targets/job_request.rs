//! Any job request (prost bytes) through the request validation: refused with a named field,
//! or turned into settings that are inside every bound and whose memory estimate is finite
//! (no overflow, no panic).
#![no_main]
use ciql_server::api::convert;
use libfuzzer_sys::fuzz_target;
use prost::Message as _;

fuzz_target!(|bytes: &[u8]| {
    let Ok(r) = ciql_proto::v1::CreateJobRequest::decode(bytes) else { return };
    match convert::job_request(&r) {
        Ok(job) => {
            job.config.validate().expect("accepted settings validate again");
            assert!(job.report_every >= 1);
            assert!(job.seeds.iter().all(|&s| s <= i64::MAX as u64));
            let bytes = job.config.estimated_memory_bytes(50, 7, 1_000_000);
            assert!(bytes > 0 && bytes < u64::MAX / 2, "{bytes}");
        }
        Err(ciql_server::error::Error::InvalidArgument { .. }) => {}
        Err(other) => panic!("unexpected error kind: {other:?}"),
    }
});
