"""Shared fixtures: the repository, the `aap` binary the Rust tests built
(`target/release/aap`, or `AAP_BIN`), and a runner for it."""

import os
import subprocess

import pytest

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", ".."))


@pytest.fixture(scope="session")
def aap_bin():
    b = os.environ.get("AAP_BIN", os.path.join(ROOT, "target", "release", "aap"))
    if not os.path.isfile(b):
        pytest.fail(f"no aap binary at {b}: run `cargo build --release` (or set AAP_BIN)")
    return b


@pytest.fixture(scope="session")
def run_aap(aap_bin):
    def run(*args):
        out = subprocess.run([aap_bin, *map(str, args)], capture_output=True, text=True, cwd=ROOT, env={**os.environ, "RUST_LOG": "warn"})
        assert out.returncode == 0, f"aap {' '.join(map(str, args))}: {out.stderr}"
        return out.stdout

    return run


@pytest.fixture(scope="session")
def splits(tmp_path_factory, run_aap):
    d = tmp_path_factory.mktemp("splits")
    run_aap("dataset", "splits", "--scenes", os.path.join(ROOT, "assets", "scenes"), "--out", d,
            "--train-episodes", 2, "--val-episodes", 2, "--test-episodes", 3)
    return d
