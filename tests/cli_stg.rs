//! `so2-madt stg` end to end through the binary.

mod common;

use common::so2_madt;

#[test]
fn relabels_a_trajectory() -> anyhow::Result<()> {
    let (ok, out, err) = so2_madt(
        &[
            "stg",
            "--limit",
            "unit_lost=2",
            "--limit",
            "area=4",
            "--violations",
            "-",
        ],
        Some("[[0, 1], [1, 2], [2, 0]]"),
    );
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out)?;
    assert_eq!(
        v["stg"],
        serde_json::json!([[2.0, 4.0], [2.0, 3.0], [1.0, 1.0]])
    );
    assert_eq!(v["episode_cost"], serde_json::json!([3.0, 3.0]));
    assert_eq!(v["exceeded"], serde_json::json!([true, false]));

    let (ok, out, _) = so2_madt(
        &[
            "stg",
            "--limit",
            "unit_lost=2",
            "--violations",
            "-",
            "--normalised",
        ],
        Some("[[1], [1]]"),
    );
    assert!(ok);
    let v: serde_json::Value = serde_json::from_str(&out)?;
    assert_eq!(v["stg"], serde_json::json!([[1.0], [0.5]]));
    Ok(())
}

#[test]
fn bad_input_says_what_is_wrong() {
    let cases: [(&[&str], &str, &str); 5] = [
        (
            &["stg", "--limit", "unit_lost", "--violations", "-"],
            "[]",
            "is not NAME=V",
        ),
        (
            &["stg", "--limit", "unit_lost=0", "--violations", "-"],
            "[]",
            "must be finite and > 0",
        ),
        (
            &["stg", "--limit", "a=1", "--violations", "-"],
            "[[0, 1]]",
            "step 0 has 2 violation values",
        ),
        (
            &["stg", "--limit", "a=1", "--violations", "-"],
            "[[-1]]",
            "must be finite and >= 0",
        ),
        (
            &[
                "stg",
                "--limit",
                "a=1",
                "--violations",
                "/nonexistent/v.json",
            ],
            "",
            "reading violations",
        ),
    ];
    for (args, stdin, message) in cases {
        let (ok, _, err) = so2_madt(args, Some(stdin));
        assert!(!ok, "{args:?} should fail");
        assert!(err.contains(message), "{args:?}: `{err}` lacks `{message}`");
    }
}
