//! Without the MJCF files the environment says how to get them (its own test binary: it sets
//! a process-wide variable).
#![cfg(feature = "mujoco")]

use madt_envs::EnvError;
use madt_envs::mamujoco::MaMujocoEnv;

#[test]
fn missing_assets_name_the_setup_script() {
    let empty = std::env::temp_dir().join("so2-madt-no-mujoco-assets");
    std::fs::create_dir_all(&empty).unwrap();
    // SAFETY: the only test of this binary; nothing else reads the environment concurrently.
    unsafe { std::env::set_var("SO2_MADT_MUJOCO_ASSETS", &empty) };
    match MaMujocoEnv::from_id("mamujoco:HalfCheetah-2x3") {
        Err(EnvError::MujocoUnavailable(msg)) => {
            assert!(msg.contains("scripts/setup-mujoco.sh"), "{msg}")
        }
        other => panic!("expected MujocoUnavailable, got {other:?}"),
    }
}
