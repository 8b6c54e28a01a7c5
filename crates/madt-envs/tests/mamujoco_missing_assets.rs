//! Without the MJCF files the environment says how to get them, and a wrong or broken file
//! is a typed error (its own test binary: it sets a process-wide variable).
#![cfg(feature = "mujoco")]

use madt_envs::EnvError;
use madt_envs::mamujoco::MaMujocoEnv;

#[test]
fn missing_assets_name_the_setup_script() {
    let empty =
        std::env::temp_dir().join(format!("so2-madt-no-mujoco-assets-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&empty);
    std::fs::create_dir_all(&empty).unwrap();
    // SAFETY: the only test of this binary; nothing else reads the environment concurrently.
    unsafe { std::env::set_var("SO2_MADT_MUJOCO_ASSETS", &empty) };
    match MaMujocoEnv::from_id("mamujoco:HalfCheetah-2x3") {
        Err(EnvError::MujocoUnavailable(msg)) => {
            assert!(msg.contains("scripts/setup-mujoco.sh"), "{msg}")
        }
        other => panic!("expected MujocoUnavailable, got {other:?}"),
    }
    // Another robot's model under HalfCheetah's name, then a file that is not MJCF.
    let real = madt_envs::mamujoco::assets_dir_default();
    std::fs::copy(real.join("hopper.xml"), empty.join("half_cheetah.xml")).unwrap();
    match MaMujocoEnv::from_id("mamujoco:HalfCheetah-2x3") {
        Err(EnvError::Physics(msg)) => assert!(msg.contains("(nq, nv, nu, nbody)"), "{msg}"),
        other => panic!("expected Physics, got {other:?}"),
    }
    std::fs::write(empty.join("half_cheetah.xml"), "<mujoco><worldbody><body>").unwrap();
    assert!(matches!(
        MaMujocoEnv::from_id("mamujoco:HalfCheetah-2x3"),
        Err(EnvError::Physics(_))
    ));
    std::fs::remove_dir_all(&empty).unwrap();
}
