//! The environment against the real human demonstrations in ../shared (robosuite 1.2,
//! IIWA Lift). Fails with a clear message where that folder is absent (CI always has it):
//! a test that passes without running proves nothing.
use std::path::PathBuf;
use std::sync::Arc;

use ciql_server::demos::parity;
use ciql_server::demos::robosuite_hdf5;
use ciql_server::sim::env::{Env, EnvConfig};
use ciql_server::sim::lift::LiftTask;
use ciql_server::sim::scene;

fn shared_data() -> PathBuf {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../shared/data/robosuite-lift-iiwa-human");
    assert!(
        dir.join("better_30.sim.hdf5").exists(),
        "{} is absent: these tests need the shared human demonstrations (../shared beside the checkout, as CI has it)",
        dir.display()
    );
    dir
}

#[test]
fn better_demos_observations_match_and_replays_track_within_5_mm_and_lift() {
    let dir = shared_data();
    let (report, _) = parity::check_files(
        &dir.join("better_30.obs.hdf5"),
        &dir.join("better_30.sim.hdf5"),
        &scene::assets_dir(),
    )
    .unwrap();
    assert_eq!(report.demos, 30);
    assert!(report.obs_max_err_joint < 1e-9, "{report:?}");
    assert!(report.obs_max_err_pose < 1e-6, "{report:?}");
    assert!(report.replay_eef_err_mm["20"].median < 5.0, "{report:?}");
    assert!(report.replay_lift_fraction >= 0.9, "{report:?}");
}

#[test]
fn worse_demos_observations_match_and_replays_track_within_5_mm() {
    let dir = shared_data();
    let (report, _) = parity::check_files(
        &dir.join("worse_30.obs.hdf5"),
        &dir.join("worse_30.sim.hdf5"),
        &scene::assets_dir(),
    )
    .unwrap();
    assert_eq!(report.demos, 30);
    assert!(report.obs_max_err_joint < 1e-9, "{report:?}");
    assert!(report.obs_max_err_pose < 1e-6, "{report:?}");
    assert!(report.replay_eef_err_mm["20"].median < 5.0, "{report:?}");
}

fn names(
    model: &mujoco_rs::prelude::MjModel,
    kind: mujoco_rs::prelude::MjtObjBase,
    count: usize,
) -> Vec<String> {
    (0..count).filter_map(|i| model.id_to_name(kind, i).map(str::to_owned)).collect()
}

#[test]
fn the_composed_scene_has_the_recorded_names_and_moves_like_it() {
    use mujoco_rs::prelude::MjtObjBase;
    let dir = shared_data();
    let assets = scene::assets_dir();
    let mut worst_mm = 0.0f64;
    for file in ["better_30.sim.hdf5", "worse_30.sim.hdf5"] {
        let recorded_file = robosuite_hdf5::read(&dir.join(file)).unwrap();
        for demo in recorded_file.demos.iter().step_by(6) {
            let recorded = Arc::new(
                scene::load_recorded(demo.model_file.as_deref().unwrap(), &assets).unwrap(),
            );
            let cube = recorded.name_to_id(MjtObjBase::mjOBJ_GEOM, "cube_g0").unwrap();
            let config = scene::LiftSceneConfig {
                cube_half_size: recorded.geom_size()[cube],
                ..Default::default()
            };
            let composed = Arc::new(scene::compose_lift(&assets, &config).unwrap().model);
            let (r, c) = (recorded.ffi(), composed.ffi());
            assert_eq!((r.nq, r.nv, r.nu), (c.nq, c.nv, c.nu));
            for (kind, nr, nc) in [
                (MjtObjBase::mjOBJ_JOINT, r.njnt, c.njnt),
                (MjtObjBase::mjOBJ_ACTUATOR, r.nu, c.nu),
                (MjtObjBase::mjOBJ_SITE, r.nsite, c.nsite),
            ] {
                let ours = names(&composed, kind, nc as usize);
                for name in names(&recorded, kind, nr as usize) {
                    assert!(
                        ours.contains(&name),
                        "{kind:?} {name} missing from the composed scene"
                    );
                }
            }
            // The same joints in the same order: the recorded state vector means the same.
            assert_eq!(
                names(&recorded, MjtObjBase::mjOBJ_JOINT, r.njnt as usize),
                names(&composed, MjtObjBase::mjOBJ_JOINT, c.njnt as usize)
            );

            let mut env_r = Env::new(
                recorded.clone(),
                Box::new(LiftTask::new(&recorded).unwrap()),
                EnvConfig::default(),
            )
            .unwrap();
            let mut env_c = Env::new(
                composed.clone(),
                Box::new(LiftTask::new(&composed).unwrap()),
                EnvConfig::default(),
            )
            .unwrap();
            // Kinematics: every recorded state seen the same in both scenes (all 50 numbers).
            for t in (0..demo.len()).step_by(10) {
                let (a, b) = (
                    env_r.observe_recorded_state(demo.state(t)).unwrap(),
                    env_c.observe_recorded_state(demo.state(t)).unwrap(),
                );
                let worst = a.iter().zip(&b).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max);
                assert!(worst < 1e-9, "{} state {t}: observations differ by {worst}", demo.name);
            }
            // Dynamics: the same actions move both alike, through the grasp and the lift.
            env_r.set_state(demo.state(0)).unwrap();
            env_c.set_state(demo.state(0)).unwrap();
            let (mut lifted_r, mut lifted_c) = (false, false);
            for (k, action) in demo.actions().iter().enumerate() {
                let (a, b) = (env_r.step(action), env_c.step(action));
                lifted_r |= a.success;
                lifted_c |= b.success;
                if k < 50 {
                    let err = (31..34)
                        .map(|i| (a.observation[i] - b.observation[i]).powi(2))
                        .sum::<f64>()
                        .sqrt();
                    worst_mm = worst_mm.max(err * 1e3);
                }
            }
            assert_eq!(
                lifted_r, lifted_c,
                "{}: lifted in the recorded scene {lifted_r}, in the composed one {lifted_c}",
                demo.name
            );
        }
    }
    eprintln!(
        "composed vs recorded scene, worst end-effector gap over 50 actions: {worst_mm:.4} mm"
    );
    assert!(worst_mm < 1.0, "{worst_mm} mm");
}
