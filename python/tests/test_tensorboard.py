"""`aap train` and `aap pretrain` write TensorBoard event files that the
`tensorboard` package reads back equal to `metrics.jsonl`."""

import json
import math
import os

import pytest

from conftest import ROOT

ea = pytest.importorskip("tensorboard.backend.event_processing.event_accumulator")


def scalars(path):
    acc = ea.EventAccumulator(str(path), size_guidance={ea.SCALARS: 0})
    acc.Reload()
    return {t: [(e.step, e.value) for e in acc.Scalars(t)] for t in acc.Tags()["scalars"]}


def flat(prefix, v, out):
    if isinstance(v, bool) or v is None or isinstance(v, (str, list)):
        return
    if isinstance(v, dict):
        for k, x in v.items():
            flat(f"{prefix}/{k}" if prefix else k, x, out)
    elif math.isfinite(v):
        out[prefix] = v


def test_ppo_events_equal_metrics_jsonl_and_survive_a_resume(run_aap, tmp_path):
    cfg = os.path.join(ROOT, "assets", "configs", "train_particle_pointnav.toml")
    out = tmp_path / "run"
    common = ["--config", cfg, "--set", "ppo.num_envs=8", "--set", "ppo.rollout=16", "--out", out]
    run_aap("train", *common, "--steps", 384)
    # Continue the run: the events are cut back and extended like the JSON.
    run_aap("train", *common, "--steps", 640, "--resume")
    lines = [json.loads(l) for l in open(out / "metrics.jsonl")]
    assert len(lines) == 5
    got = scalars(out)
    want = {}
    for l in lines:
        f = {}
        flat("train", l, f)
        for tag, v in f.items():
            want.setdefault(tag, []).append((l["env_steps"], v))
    assert set(got) == set(want)
    for tag, pts in want.items():
        assert [s for s, _ in got[tag]] == [s for s, _ in pts], tag
        for (_, a), (_, b) in zip(got[tag], pts):
            assert a == pytest.approx(b, rel=1e-6, abs=1e-12), tag
    # `aap eval --tensorboard` adds the held-out numbers at the checkpoint's steps.
    run_aap("eval", "--checkpoint", out / "checkpoint", "--particle-drifts", "120,180", "--episodes", 4,
            "--tensorboard", out, "--out", tmp_path / "eval")
    res = json.load(open(tmp_path / "eval" / "results.json"))
    got = scalars(out)
    for split in res["splits"]:
        tag = f"eval/{split['name']}/sr"
        assert got[tag] == [(640, pytest.approx(split["aggregate"]["sr"]["mean"]))], tag


def test_pretrain_events_equal_metrics_jsonl(run_aap, tmp_path):
    data = tmp_path / "data"
    run_aap("dataset", "generate", "--config", os.path.join(ROOT, "assets", "configs", "dataset.toml"),
            "--set", "episodes=4", "--set", "max_steps=24", "--out", data)
    out = tmp_path / "pre"
    run_aap("pretrain", "--data", data, "--val", data, "--out", out, "--steps", 4, "--window", 4,
            "--eval-every", 2, "--val-batches", 1)
    lines = [json.loads(l) for l in open(out / "metrics.jsonl")]
    got = scalars(out)
    assert got["pretrain/val_mse"] == [(l["step"], pytest.approx(l["val_mse"], rel=1e-6)) for l in lines]
