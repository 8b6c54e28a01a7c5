import os
import pathlib
import subprocess

import pytest

REPO = pathlib.Path(__file__).resolve().parents[2]


@pytest.fixture(scope="session")
def cli():
    """The `so2-madt` binary: $SO2_MADT_BIN, or the workspace's debug build (the README's
    test command builds it before running these)."""
    target = pathlib.Path(os.environ.get("CARGO_TARGET_DIR", REPO / "target"))
    binary = pathlib.Path(os.environ.get("SO2_MADT_BIN", target / "debug" / "so2-madt"))
    if not binary.is_file():
        pytest.fail(f"{binary} not found: build it with `cargo build` or set SO2_MADT_BIN")

    def run(*args: str) -> str:
        return subprocess.run(
            [str(binary), *args], check=True, capture_output=True, text=True
        ).stdout

    return run
