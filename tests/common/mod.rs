//! Running the `so2-madt` binary from tests.

use std::io::Write;
use std::process::{Command, Stdio};

/// Runs `so2-madt args` with `stdin`; returns (success, stdout, stderr).
pub fn so2_madt(args: &[&str], stdin: Option<&str>) -> (bool, String, String) {
    so2_madt_with(args, stdin, &[])
}

/// [`so2_madt`] with the environment variables `vars` set.
pub fn so2_madt_with(
    args: &[&str],
    stdin: Option<&str>,
    vars: &[(&str, &str)],
) -> (bool, String, String) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_so2-madt"))
        .args(args)
        .envs(vars.iter().copied())
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("the binary starts");
    // The binary may reject its arguments and exit before reading stdin: a broken pipe
    // then is expected, any other write error is not.
    match child
        .stdin
        .take()
        .expect("piped")
        .write_all(stdin.unwrap_or("").as_bytes())
    {
        Err(e) if e.kind() != std::io::ErrorKind::BrokenPipe => panic!("writing stdin: {e}"),
        _ => {}
    }
    let out = child.wait_with_output().expect("the binary ends");
    (
        out.status.success(),
        String::from_utf8(out.stdout).expect("utf-8"),
        String::from_utf8(out.stderr).expect("utf-8"),
    )
}
