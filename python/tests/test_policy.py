"""A shipped checkpoint in a Python loop: the same actions as `aap eval`
on the same episode, reproducible sampling, clear errors."""

import json
import os
import shutil

import numpy as np
import pytest

import aap
from conftest import ROOT

TEST = os.path.join(ROOT, "assets", "scenes", "test")


@pytest.mark.parametrize("name", ["aap_pointnav", "embclip_pointnav"])
def test_actions_equal_aap_eval_on_the_same_episode(name, run_aap, splits, tmp_path):
    ckpt = aap.shipped(name)
    run_aap("eval", "--checkpoint", ckpt, "--splits", splits, "--split", "test_dr_+90", "--episodes", 1,
            "--envs", 1, "--greedy", "--trajectories", 1, "--out", tmp_path)
    traj = json.load(open(tmp_path / "results.json"))["splits"][0]["trajectories"][0]
    policy = aap.Policy.load(ckpt, greedy=True)
    assert policy.model == name.split("_")[0]
    env = aap.NavEnv(scenes=TEST, **policy.env_kwargs)
    obs, _ = env.reset(options={"spec": traj["spec"]})
    policy.reset()
    actions = []
    for _ in range(len(traj["actions"])):
        a = policy.act(obs)
        actions.append(a)
        obs, _, term, trunc, info = env.step(a)
        if term or trunc:
            break
    assert actions == traj["actions"]
    assert info["success"] == traj["success"]


def _actions(env, policy, env_seed, policy_seed, steps=40):
    """The policy's actions in one episode of `env` (at most `steps`)."""
    obs, _ = env.reset(seed=env_seed)
    policy.reset(seed=policy_seed)
    out = []
    for _ in range(steps):
        a = policy.act(obs)
        out.append(a)
        obs, _, term, trunc, _ = env.step(a)
        if term or trunc:
            break
    return out


def test_sampling_is_seeded_and_reset_clears_the_memory():
    env = aap.NavEnv(scenes=TEST)
    policy = aap.Policy.load(aap.shipped("aap_pointnav"), seed=5)

    def episode(seed):
        return _actions(env, policy, 11, seed)

    assert episode(5) == episode(5)
    assert episode(5) != episode(6)


def test_a_cold_temperature_acts_as_greedy_and_zero_is_refused():
    env = aap.NavEnv(scenes=TEST)
    ckpt = aap.shipped("aap_pointnav")

    def episode(policy):
        return _actions(env, policy, 3, 1)

    assert episode(aap.Policy.load(ckpt, temperature=1e-6)) == episode(aap.Policy.load(ckpt, greedy=True))
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="temperature"):
            aap.Policy.load(ckpt, temperature=bad)


def test_bad_observations_are_refused_by_name():
    policy = aap.Policy.load(aap.shipped("embclip_pointnav"))
    good = {"rgb": np.zeros((64, 64, 3), np.uint8), "gps_compass": np.zeros(2, np.float32)}
    assert 0 <= policy.act(good) < aap.NUM_ACTIONS
    with pytest.raises(ValueError, match="rgb"):
        policy.act({**good, "rgb": np.zeros((32, 32, 3), np.uint8)})
    with pytest.raises(ValueError, match="gps_compass"):
        policy.act({"rgb": good["rgb"]})
    with pytest.raises(RuntimeError, match="model.json"):
        aap.Policy.load(ROOT)


@pytest.mark.parametrize("name", ["aap_pointnav", "embclip_pointnav", "aap_objectnav", "aap_particle_pointnav"])
def test_env_kwargs_are_the_checkpoints_env(name):
    ckpt = aap.shipped(name)
    env = json.load(open(os.path.join(ckpt, "env.json")))
    kw = aap.Policy.load(ckpt).env_kwargs
    if env["family"] == "nav":
        cam = env["camera"]
        assert kw == {"task": "objectnav" if "objectnav" in name else "pointnav", "width": cam["width"],
                      "height": cam["height"], "hfov": cam["hfov"], "pitch": cam["pitch"],
                      "max_steps": env["task"]["max_steps"]}
        obs, _ = aap.NavEnv(scenes=TEST, **kw).reset(seed=0)
        assert obs["rgb"].shape == (cam["height"], cam["width"], 3)
    else:
        assert kw == {"task": "pointnav", "max_steps": env["config"]["max_steps"]}
        aap.ParticleEnv(**kw).reset(seed=0)


def test_a_camera_the_python_envs_cannot_build_is_refused_by_name(tmp_path):
    ckpt = tmp_path / "ckpt"
    shutil.copytree(aap.shipped("embclip_pointnav"), ckpt)
    env = json.load(open(ckpt / "env.json"))
    env["camera"]["eye_height"] = 1.2
    json.dump(env, open(ckpt / "env.json", "w"))
    policy = aap.Policy.load(ckpt)  # it still acts on frames from elsewhere
    with pytest.raises(ValueError, match="eye_height"):
        policy.env_kwargs
