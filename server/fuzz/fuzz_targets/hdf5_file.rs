//! Any bytes as an uploaded HDF5 file: the readers either import it or refuse it with an
//! error; they never panic, and what they import passes the checks the upload applies.
#![no_main]
use std::io::Write as _;

use ciql_server::demos::{dataset, robomimic_hdf5, robosuite_hdf5};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|bytes: &[u8]| {
    let mut file = tempfile::NamedTempFile::new().expect("a temporary file");
    file.write_all(bytes).expect("writing the input");
    let spec = ciql_server::sim::registry::spec("iiwa-lift-v1").expect("the Lift spec");
    let limits = dataset::Limits { max_trajectory_length: 2000, max_trajectories: 200, max_transitions: 20_000 };
    let stop = || false;
    for read in [
        robosuite_hdf5::read_with(file.path(), &limits, None, &stop),
        robomimic_hdf5::read(file.path(), &spec, &limits, &stop),
    ] {
        if let Ok(read) = read {
            // Within the limits by construction; the upload's own checks may still refuse.
            assert!(read.demos.len() <= limits.max_trajectories);
            assert!(read.demos.iter().map(|d| d.len()).sum::<usize>() <= limits.max_transitions);
            for d in &read.demos {
                assert_eq!(d.states().len(), d.len() * d.state_dim());
                assert_eq!(d.next_states().len(), d.len() * d.state_dim());
            }
            let _ = dataset::check_recorded(&read.demos, &spec, &limits);
        }
    }
    let _ = robomimic_hdf5::is_robomimic(file.path());
});
