"""Env steps/s from Python against `aap bench sim` on the same settings,
measured in the same run (one scene, 64x64 RGB, d_m 0.1 m, d_r 15°, random
actions other than End):

    python -m aap.bench [--envs 16] [--seconds 5] [--aap target/release/aap]

Python and Rust runs alternate (`--repeats` pairs) so a change in the
machine's load hits both; prints a JSON summary with every run, the
medians and the Python overhead.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import tempfile
import time

import numpy as np

from . import _core, assets
from .envs import NavVectorEnv


def python_rate(scene: str, envs: int, seconds: float, size: int) -> dict:
    with tempfile.TemporaryDirectory() as d:
        os.symlink(os.path.abspath(scene), os.path.join(d, os.path.basename(scene)))
        env = NavVectorEnv(num_envs=envs, scenes=d, width=size, height=size, drift_m=(0.1, 0.1), drift_r=(15.0, 15.0))
        env.reset(seed=0)
        rng = np.random.default_rng(5)
        end = _core.NUM_ACTIONS - 1
        for _ in range(5):  # warm-up: uploads, first renders
            env.step(rng.integers(0, end, envs))
        steps, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            env.step(rng.integers(0, end, envs))
            steps += envs
        dt = time.perf_counter() - t0
        env.close()
    return {"envs": envs, "steps": steps, "seconds": dt, "steps_per_second": steps / dt}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--envs", type=int, default=16, choices=[1, 16], help="the env counts `aap bench sim` measures")
    p.add_argument("--seconds", type=float, default=5.0)
    p.add_argument("--aap", default=os.path.join(assets(), "..", "target", "release", "aap"))
    p.add_argument("--scene", default=os.path.join(assets(), "scenes", "train", "house_1_000.glb"))
    p.add_argument("--repeats", type=int, default=3, help="alternated Python / Rust pairs; medians reported")
    a = p.parse_args()
    pys, rusts, adapter = [], [], None
    for _ in range(a.repeats):
        pys.append(python_rate(a.scene, a.envs, a.seconds, 64))
        out = subprocess.run([a.aap, "bench", "sim", "--json", "--scene", a.scene, "--seconds", str(a.seconds)],
                             capture_output=True, text=True, check=True)
        rust = json.loads(out.stdout)
        adapter = rust["adapter"]
        rusts.append(next(r for r in rust["navigation"] if r["mode"] == "RGB 64x64" and r["envs"] == a.envs))
    py = float(np.median([r["steps_per_second"] for r in pys]))
    rs = float(np.median([r["steps_per_second"] for r in rusts]))
    print(json.dumps({
        "adapter": adapter,
        "scene": a.scene,
        "envs": a.envs,
        "seconds_per_run": a.seconds,
        "python_steps_per_second": [r["steps_per_second"] for r in pys],
        "rust_steps_per_second": [r["steps_per_second"] for r in rusts],
        "python_median": py,
        "rust_median": rs,
        "python_over_rust": py / rs,
        "overhead": 1.0 - py / rs,
    }, indent=2))


if __name__ == "__main__":
    main()
