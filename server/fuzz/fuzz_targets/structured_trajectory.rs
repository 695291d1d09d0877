//! Any trajectory message (prost bytes) through the structured-upload conversion: it is
//! converted or refused with a field, never a panic; a converted one is consistent.
#![no_main]
use ciql_server::demos::dataset;
use libfuzzer_sys::fuzz_target;
use prost::Message as _;

fuzz_target!(|bytes: &[u8]| {
    let Ok(t) = ciql_proto::v1::Trajectory::decode(bytes) else { return };
    let spec = ciql_server::sim::registry::spec("iiwa-lift-v1").expect("the Lift spec");
    let limits = dataset::Limits { max_trajectory_length: 2000, ..dataset::Limits::default() };
    let structured = ciql_server::api::convert::structured(t);
    match dataset::from_structured(0, structured, &spec, &limits) {
        Ok(d) => {
            assert!(!d.is_empty() && d.len() <= limits.max_trajectory_length);
            assert_eq!(d.states().len(), d.len() * 50);
            assert_eq!(d.next_states().len(), d.len() * 50);
            // Every stored number is finite and within the bounds Act takes.
            assert!(d.observations().iter().all(|v| v.is_finite() && v.abs() <= 1e6));
            dataset::check_recorded(&[d], &spec, &limits).expect("a converted trajectory passes the file checks");
        }
        Err(ciql_server::error::Error::InvalidArgument { field, .. }) => assert!(field.starts_with("trajectories[0]."), "{field}"),
        Err(ciql_server::error::Error::ResourceExhausted(_)) => {}
        Err(other) => panic!("unexpected error kind: {other:?}"),
    }
});
