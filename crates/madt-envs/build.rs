//! With the `mujoco` feature: stops early, naming the set-up script, when libmujoco is not
//! where `.cargo/config.toml` says, and embeds that folder as an rpath so this package's
//! tests, benches and binaries load the library without `LD_LIBRARY_PATH`. The root package
//! runs this same script for the CLI.

fn main() {
    println!("cargo::rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    if std::env::var_os("CARGO_FEATURE_MUJOCO").is_none() {
        return;
    }
    let Some(dir) = std::env::var_os("MUJOCO_DYNAMIC_LINK_DIR") else {
        panic!("the `mujoco` feature needs MUJOCO_DYNAMIC_LINK_DIR (set by .cargo/config.toml)");
    };
    let dir = std::path::PathBuf::from(dir);
    if !dir.join("libmujoco.so").is_file() {
        panic!(
            "the `mujoco` feature needs libmujoco 3.17.0 in {}: run scripts/setup-mujoco.sh",
            dir.display()
        );
    }
    println!("cargo::rustc-link-arg=-Wl,-rpath,{}", dir.display());
}
