//! Every input kept under fuzz/regressions/TARGET (crashes the fuzzers once found, and inputs
//! written to reach the corners they found) through the fuzz targets' own bodies: each must
//! be refused or accepted, never panic.

#[path = "../fuzz/src/lib.rs"]
mod harness;

fn replay(target: &str, body: fn(&[u8])) {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("fuzz/regressions")
        .join(target);
    let mut inputs: Vec<_> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .map(|e| e.unwrap().path())
        .collect();
    inputs.sort();
    assert!(!inputs.is_empty(), "{}: no inputs", dir.display());
    for input in inputs {
        let data = std::fs::read(&input).unwrap();
        let outcome = std::panic::catch_unwind(|| body(&data));
        assert!(outcome.is_ok(), "{} panicked", input.display());
    }
}

#[test]
fn checkpoint_inputs_are_refused_or_loaded_without_a_panic() {
    replay("checkpoint", harness::checkpoint);
}

#[test]
fn dataset_inputs_are_refused_or_opened_without_a_panic() {
    replay("dataset", harness::dataset);
}

#[test]
fn config_inputs_are_refused_or_read_without_a_panic() {
    replay("config", harness::config);
}
