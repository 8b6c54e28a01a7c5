//! `so2-madt stg` end to end through the binary.

use std::process::Command;

fn so2_madt(args: &[&str], stdin: Option<&str>) -> (bool, String, String) {
    use std::io::Write;
    let mut child = Command::new(env!("CARGO_BIN_EXE_so2-madt"))
        .args(args)
        .stdin(std::process::Stdio::piped())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("the binary starts");
    // The binary may reject its arguments and exit before reading stdin: a broken pipe
    // then is expected, any other write error is not.
    match child
        .stdin
        .take()
        .unwrap()
        .write_all(stdin.unwrap_or("").as_bytes())
    {
        Err(e) if e.kind() != std::io::ErrorKind::BrokenPipe => panic!("writing stdin: {e}"),
        _ => {}
    }
    let out = child.wait_with_output().unwrap();
    (
        out.status.success(),
        String::from_utf8(out.stdout).unwrap(),
        String::from_utf8(out.stderr).unwrap(),
    )
}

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
