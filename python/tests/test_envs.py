"""The Gymnasium environments: spaces, the env checker, seeding, equality
with the Rust simulator on the same episode, vector envs, rollouts."""

import json
import os

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import aap
from conftest import ROOT

IDS = ["aap/PointNav-v0", "aap/ObjectNav-v0", "aap/ParticlePointNav-v0", "aap/ParticleObjectPush-v0"]
VAL = os.path.join(ROOT, "assets", "scenes", "val")


def make(env_id, **kw):
    if "Particle" not in env_id:
        kw.setdefault("scenes", VAL)
        kw.setdefault("max_steps", 60)
    return gym.make(env_id, **kw)


@pytest.mark.parametrize("env_id", IDS)
def test_env_checker_passes(env_id):
    env = make(env_id)
    check_env(env.unwrapped, skip_render_check=True)
    env.close()


@pytest.mark.parametrize("env_id", IDS)
def test_spaces_seeding_and_a_random_rollout(env_id):
    env = make(env_id)
    obs, info = env.reset(seed=7)
    assert env.observation_space.contains(obs), obs
    assert isinstance(env.action_space, gym.spaces.Discrete)
    if isinstance(obs, dict):
        assert obs["rgb"].dtype == np.uint8 and obs["rgb"].shape == (64, 64, 3)
        assert obs["gps_compass"].dtype == np.float32
        assert obs["rgb"].std() > 0, "a blank frame"
        assert ("target" in obs) == ("ObjectNav" in env_id)
    else:
        assert obs.dtype == np.float32
    # The same seed, the same episode and the same steps.
    rng = np.random.default_rng(0)
    actions = rng.integers(0, env.action_space.n, 400)
    def roll():
        o, _ = env.reset(seed=7)
        seen = [o]
        for a in actions:
            o, r, term, trunc, info = env.step(int(a))
            assert isinstance(r, float) and isinstance(term, bool)
            assert info["delta"].dtype == np.float32
            seen.append(o)
            if term or trunc:
                return seen, info
        return seen, info
    a, info_a = roll()
    b, _ = roll()
    assert len(a) == len(b)
    for x, y in zip(a, b):
        if isinstance(x, dict):
            for k in x:
                np.testing.assert_array_equal(x[k], y[k])
        else:
            np.testing.assert_array_equal(x, y)
    if "Particle" not in env_id:
        # 60 steps at most: the episode ends, with its metrics.
        assert info_a["episode"] is not None and len(a) <= 61
    # Another seed, another episode.
    o1, i1 = env.reset(seed=7)
    o2, i2 = env.reset(seed=8)
    assert i1["spec"] != i2["spec"]
    env.close()


def test_rendering_returns_the_frame():
    env = make("aap/PointNav-v0", render_mode="rgb_array")
    obs, _ = env.reset(seed=1)
    np.testing.assert_array_equal(env.render(), obs["rgb"])
    env.close()


def test_python_env_equals_the_rust_simulator_on_one_episode(run_aap, tmp_path):
    """`aap play` (the Rust CLI) and the Python env replay one spec with
    one action sequence: the same frames and the same Δs."""
    actions = [0, 0, 5, 1, 0, 9, 0]
    scene = os.path.join(VAL, "house_2_000.glb")
    run_aap("play", scene, "--actions", ",".join(map(str, actions)), "--drift-m", 0.1, "--drift-r", 20,
            "--width", 64, "--height", 64, "--out", tmp_path)
    play = json.load(open(tmp_path / "play.json"))
    env = aap.NavEnv(scenes=VAL)
    obs, info = env.reset(options={"spec": play["spec"]})
    assert info["spec"] == play["spec"]
    frames = sorted(os.listdir(tmp_path / "frames"))
    png = json.dumps({"width": 64, "height": 64, "encoding": "png", "depth": False})
    decoded = aap._core.decode_rgb(png, [open(tmp_path / "frames" / f, "rb").read() for f in frames])
    ours = [obs["rgb"]]
    for a, step in zip(actions, play["steps"]):
        obs, reward, term, trunc, info = env.step(a)
        # play.json holds the shortest decimal of each f32: back to f32, exact.
        np.testing.assert_array_equal(info["delta"], np.asarray(step["motion"]["delta"], np.float32))
        assert info["collided"] == step["motion"]["collided"]
        assert reward == pytest.approx(step["reward"], abs=1e-6)
        ours.append(obs["rgb"])
    # `aap play` writes the start frame and one after each action.
    assert len(decoded) == len(actions) + 1
    for k, f in enumerate(decoded):
        np.testing.assert_array_equal(f, ours[k], err_msg=f"frame {k}")


def test_nav_vector_env_replays_a_spec_file_like_the_single_env(splits):
    specs = os.path.join(splits, "test_dr_+90.jsonl")
    venv = aap.NavVectorEnv(num_envs=2, scenes=VAL, specs=specs)
    obs, _ = venv.reset()
    assert obs["rgb"].shape == (2, 64, 64, 3) and venv.observation_space.contains(obs)
    first = [json.loads(l) for l in open(specs)][:2]
    single = aap.NavEnv(scenes=VAL)
    for k, spec in enumerate(first):
        o, _ = single.reset(options={"spec": spec})
        np.testing.assert_array_equal(obs["rgb"][k], o["rgb"])
    seen_end = False
    for _ in range(600):
        obs, rew, term, trunc, infos = venv.step(np.full(2, 15))  # End: every episode stops
        assert rew.dtype == np.float32 and term.shape == (2,)
        if "episode_metrics" in infos:
            seen_end = True
            assert infos["_episode_metrics"].any()
        if not infos["_delta"].any():
            break
    assert seen_end
    # Three specs over two slots: afterwards every slot is inactive.
    assert not infos["_delta"].any()


def test_particle_vector_env_keeps_the_final_observation():
    venv = gym.make_vec("aap/ParticlePointNav-v0", num_envs=4, vectorization_mode="vector_entry_point", max_steps=5)
    obs, _ = venv.reset(seed=3)
    assert obs.shape == (4, venv.single_observation_space.shape[0])
    for t in range(5):
        obs, rew, term, trunc, infos = venv.step(venv.action_space.sample())
    assert trunc.all() or term.any()
    assert infos["final_obs"].shape == obs.shape and infos["_final_obs"].all()
    assert infos["_episode_metrics"].all()
    venv.close()


def test_bad_arguments_name_the_field():
    with pytest.raises(ValueError, match="task"):
        aap.NavEnv(scenes=VAL, task="nope")
    with pytest.raises(ValueError, match="drift_m"):
        aap.NavEnv(scenes=VAL, drift_m=(0.1, -0.1))
    env = aap.NavEnv(scenes=VAL)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="out of range"):
        env.step(16)
    with pytest.raises(ValueError, match="spec"):
        env.reset(options={"spec": {"scene": 3}})
    with pytest.raises(RuntimeError, match="no .glb"):
        aap.NavEnv(scenes=ROOT)


def test_semantic_frames_show_the_objectnav_target_as_success_sees_it():
    env = aap.NavEnv(scenes=VAL, task="objectnav", semantic=True, max_steps=60)
    venv = aap.NavVectorEnv(num_envs=2, scenes=VAL, task="objectnav", semantic=True, max_steps=60)
    check_env(env, skip_render_check=True)
    obs, _ = env.reset(seed=3)
    vobs, _ = venv.reset()
    assert env.observation_space.contains(obs) and venv.observation_space.contains(vobs)
    assert obs["semantic"].shape == (64, 64) and obs["semantic"].dtype == np.uint8
    assert vobs["semantic"].shape == (2, 64, 64)
    # Random actions: objects come into view (the Rust tests check the
    # target's class against the success rule), no class beyond the 12.
    rng, objects = np.random.default_rng(0), 0
    for _ in range(60):
        obs, _, term, trunc, _ = env.step(int(rng.integers(0, 15)))
        assert obs["semantic"].max() <= len(aap.OBJECTNAV_CATEGORIES)
        objects += int((obs["semantic"] > 0).any())
        if term or trunc:
            obs, _ = env.reset()
    assert objects > 0
    assert "semantic" not in aap.NavEnv(scenes=VAL, task="objectnav").reset(seed=3)[0]
