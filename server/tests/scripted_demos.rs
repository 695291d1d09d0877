//! The scripted demonstrator: its files import back the way the human data do, its kinds
//! have their lengths, Better succeeds, Failed never lifts, labels mark the noise.
use ciql_server::demos::parity;
use ciql_server::demos::robosuite_hdf5::{self, RecordedFile};
use ciql_server::demos::scripted::{self, Quality};
use ciql_server::sim::registry::CompiledEnv;
use ciql_server::sim::scene;

fn write_pair(
    dir: &std::path::Path,
    name: &str,
    demos: &[scripted::ScriptedDemo],
) -> (std::path::PathBuf, std::path::PathBuf) {
    let file = |obs: bool| RecordedFile {
        env: "Lift".into(),
        env_args: serde_json::json!({"env_name": "Lift"}),
        demos: demos.iter().map(|d| if obs { d.obs.clone() } else { d.sim.clone() }).collect(),
    };
    let (obs, sim) = (dir.join(format!("{name}.obs.hdf5")), dir.join(format!("{name}.sim.hdf5")));
    robosuite_hdf5::write(&obs, &file(true)).unwrap();
    robosuite_hdf5::write(&sim, &file(false)).unwrap();
    (obs, sim)
}

#[test]
fn each_kind_has_its_lengths_better_succeeds_and_failed_never_lifts() {
    let compiled = CompiledEnv::build("iiwa-lift-v1", 0, &scene::assets_dir()).unwrap();
    let dir = tempfile::tempdir().unwrap();
    for (quality, count) in [(Quality::Better, 20), (Quality::Worse, 6), (Quality::Failed, 3)] {
        let (demos, _) = scripted::generate_set(&compiled, quality, count, 100).unwrap();
        let (obs_path, sim_path) = write_pair(dir.path(), &format!("{quality:?}"), &demos);
        let imported = robosuite_hdf5::read(&obs_path).unwrap();
        assert_eq!(imported.demos.len(), count);
        for (demo, original) in imported.demos.iter().zip(&demos) {
            assert!(quality.lengths().contains(&demo.len()), "{quality:?}: length {}", demo.len());
            assert_eq!(demo.state_dim(), 50);
            assert_eq!(demo, &original.obs, "{quality:?}: the file does not read back as written");
            let labels = demo.labels.as_ref().expect("labels");
            assert_eq!(labels.len(), demo.len());
            let noise = labels.iter().filter(|l| !**l).count();
            match quality {
                Quality::Better => assert_eq!(noise, 0),
                Quality::Worse => {
                    assert!(noise > demo.len() / 10, "worse with {noise} noisy of {}", demo.len())
                }
                Quality::Failed => assert_eq!(noise, demo.len()),
            }
        }
        let successes = demos.iter().filter(|d| d.success).count();
        match quality {
            Quality::Better => assert!(
                successes * 100 >= 95 * count,
                "{successes} of {count} Better demos succeed"
            ),
            Quality::Failed => assert_eq!(successes, 0),
            Quality::Worse => {}
        }
        // The files carry their scene and replay in it like the human data do.
        let (report, _) = parity::check_files(&obs_path, &sim_path, &scene::assets_dir()).unwrap();
        assert!(
            report.obs_max_err_joint < 1e-12 && report.obs_max_err_pose < 1e-9,
            "{quality:?}: {report:?}"
        );
        if quality == Quality::Better {
            assert!(report.replay_lift_fraction >= 0.9, "{report:?}");
        }
    }
}

#[test]
fn the_same_seed_generates_the_same_trajectory() {
    let compiled = CompiledEnv::build("iiwa-lift-v1", 0, &scene::assets_dir()).unwrap();
    let a = scripted::generate(&compiled, Quality::Worse, 5, "demo_1".into()).unwrap();
    let b = scripted::generate(&compiled, Quality::Worse, 5, "demo_1".into()).unwrap();
    assert_eq!(a.obs, b.obs);
    assert_eq!(a.sim, b.sim);
}
