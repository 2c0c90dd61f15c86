"""Gymnasium environments over the Rust simulator.

Single environments (`gymnasium.Env`): `NavEnv` (visual PointNav and
ObjectNav in the procedural houses) and `ParticleEnv` (the paper's particle
PointNav and ObjectPush). Vector environments (`gymnasium.vector.VectorEnv`):
`NavVectorEnv` (one batched render per step) and `ParticleVectorEnv`, both
with same-step autoreset as the Rust vector envs do it.

Registered ids: aap/PointNav-v0, aap/ObjectNav-v0, aap/ParticlePointNav-v0,
aap/ParticleObjectPush-v0 (`gymnasium.make`, `gymnasium.make_vec`).
"""

from __future__ import annotations

import json
import os

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from . import _core

_U63 = 2**63 - 1


def _default_scenes(split: str = "train") -> str:
    from . import assets

    return os.path.join(assets(), "scenes", split)


def _nav_space(task: str, width: int, height: int, depth: bool, semantic: bool) -> spaces.Dict:
    d = {
        "rgb": spaces.Box(0, 255, (height, width, 3), np.uint8),
        # PointNav GPS+compass: (distance m, angle rad, positive to the right).
        "gps_compass": spaces.Box(-np.inf, np.inf, (2,), np.float32),
        # Δs of the last action (dx right, dz forward m, dyaw clockwise deg).
        "odometry": spaces.Box(-np.inf, np.inf, (3,), np.float32),
    }
    if depth:
        d["depth"] = spaces.Box(0.0, np.inf, (height, width, 1), np.float32)
    if semantic:
        # Per pixel 1 + the ObjectNav category index of the object there, 0 elsewhere.
        d["semantic"] = spaces.Box(0, len(_core.OBJECTNAV_CATEGORIES), (height, width), np.uint8)
    if task == "objectnav":
        d["target"] = spaces.Discrete(len(_core.OBJECTNAV_CATEGORIES))
    return spaces.Dict(d)


def _nav_info(raw: str) -> dict:
    """A step's info: Δs (`delta`), `collided`, `travelled`, `pose`,
    `distance`, `success` and, on the last step, `episode` metrics."""
    info = json.loads(raw)
    motion = info.pop("motion")
    info["delta"] = np.asarray(motion["delta"], np.float32)
    info["collided"] = bool(motion["collided"])
    info["travelled"] = float(motion["travelled"])
    return info


def _nav_kwargs(task, width, height, hfov, pitch, depth, semantic, drift_m, drift_r, disabled, max_steps):
    if pitch is None:
        # ObjectNav looks down to see objects on the floor within 1 m.
        pitch = _core.OBJECTNAV_PITCH if task == "objectnav" else _core.POINTNAV_PITCH
    return dict(
        task=task,
        width=int(width),
        height=int(height),
        hfov=float(hfov),
        pitch=float(pitch),
        depth=bool(depth),
        semantic=bool(semantic),
        drift_m=(float(drift_m[0]), float(drift_m[1])),
        drift_r=(float(drift_r[0]), float(drift_r[1])),
        disabled=int(disabled),
        max_steps=int(max_steps),
    )


class NavEnv(gym.Env):
    """Visual navigation in glTF houses with drifted actions.

    Episodes are sampled from `scenes` (a folder of .glb houses; default the
    shipped training houses) at drifts d_m ~ U(drift_m) metres and
    d_r ~ U(drift_r) degrees (default: the paper's training drifts), with the
    actions of the `disabled` bitmask doing nothing. `reset(options={"spec":
    spec})` runs one exact episode instead (an `EpisodeSpec` dict, as the
    lines of `aap dataset splits` files). 16 actions: `MoveAhead`,
    `RotateRight/Left` at several magnitudes, ..., `End` (15).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        scenes: str | os.PathLike | None = None,
        task: str = "pointnav",
        width: int = 64,
        height: int = 64,
        hfov: float = 79.0,
        pitch: float | None = None,
        depth: bool = False,
        drift_m=_core.TRAIN_DRIFT_M,
        drift_r=_core.TRAIN_DRIFT_R,
        disabled: int = 0,
        max_steps: int = 500,
        render_mode: str | None = None,
        semantic: bool = False,
    ):
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode {render_mode!r}: only 'rgb_array'")
        self.render_mode = render_mode
        self.scenes = os.fspath(scenes) if scenes is not None else _default_scenes()
        self._kw = _nav_kwargs(task, width, height, hfov, pitch, depth, semantic, drift_m, drift_r, disabled, max_steps)
        self._core = _core.NavEnv(self.scenes, seed=0, **self._kw)
        self.observation_space = _nav_space(task, int(width), int(height), bool(depth), bool(semantic))
        self.action_space = spaces.Discrete(_core.NUM_ACTIONS)
        self._last = None
        self._seeded = False

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        spec = (options or {}).get("spec")
        if spec is not None:
            obs, spec_json = self._core.reset(spec=spec if isinstance(spec, str) else json.dumps(spec))
        else:
            # A seed restarts the episode stream there; later resets go on
            # through it, as Gymnasium's seeding does.
            s = None
            if seed is not None or not self._seeded:
                s = int(self.np_random.integers(0, _U63))
                self._seeded = True
            obs, spec_json = self._core.reset(seed=s)
        self._last = obs
        return obs, {"spec": json.loads(spec_json)}

    def step(self, action):
        obs, reward, terminated, truncated, info = self._core.step(int(action))
        self._last = obs
        return obs, float(reward), bool(terminated), bool(truncated), _nav_info(info)

    def render(self):
        if self.render_mode == "rgb_array" and self._last is not None:
            return self._last["rgb"].copy()
        return None

    def pose(self):
        """The agent's top-down pose `(x, z, yaw degrees)`."""
        return self._core.pose()

    def close(self):
        self._core = None


class ParticleEnv(gym.Env):
    """The paper's particle environment: a point mass whose 16 acceleration
    actions are rotated by a drift `d_r` (PointNav: reach the goal;
    ObjectPush: push the ball to the target). The drift is drawn from the
    training range U(-90°, 90°) per episode unless `drift_deg` fixes it
    (or `reset(options={"drift_deg": d})`); `options={"start": {"agent":
    [x, y], "target": [x, y], "ball": [x, y]}}` places the bodies.
    """

    metadata = {"render_modes": []}

    def __init__(self, task: str = "pointnav", drift_deg: float | None = None, max_steps: int | None = None, render_mode=None):
        if render_mode is not None:
            raise ValueError("the particle env has no renderer")
        self.render_mode = None
        self._core = _core.ParticleEnv(task, drift_deg, max_steps)
        d = self._core.obs_dim
        self.observation_space = spaces.Box(-np.inf, np.inf, (d,), np.float32)
        self.action_space = spaces.Discrete(_core.PARTICLE_NUM_ACTIONS)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        o = options or {}
        start = o.get("start")
        drift = o.get("drift_deg")
        episode_seed = int(self.np_random.integers(0, _U63))
        obs, spec = self._core.reset(
            episode_seed,
            None if drift is None else float(drift),
            None if start is None else json.dumps(start),
        )
        return obs, {"spec": json.loads(spec)}

    def step(self, action):
        obs, reward, terminated, truncated, info = self._core.step(int(action))
        info = json.loads(info)
        info["delta"] = np.asarray(info["delta"], np.float32)
        return obs, float(reward), bool(terminated), bool(truncated), info

    def close(self):
        self._core = None


def _vector_infos(raw: dict, mask_key: str = "active") -> dict:
    """Rust's per-step arrays as Gymnasium vector infos (each key with its
    `_key` mask); finished episodes' metrics under `episode_metrics`."""
    n = len(raw["episode"])
    mask = np.asarray(raw.get(mask_key, np.ones(n, bool)))
    infos = {}
    for k, v in raw.items():
        if k in ("episode", mask_key):
            continue
        infos[k] = v
        infos["_" + k] = mask
    done = np.array([e is not None for e in raw["episode"]])
    if done.any():
        metrics = np.empty(n, dtype=object)
        for i, e in enumerate(raw["episode"]):
            metrics[i] = json.loads(e) if e is not None else None
        infos["episode_metrics"] = metrics
        infos["_episode_metrics"] = done
    return infos


class NavVectorEnv(VectorEnv):
    """`num_envs` visual navigation envs stepped together (one batched
    render). A slot whose episode ends starts the next one in the same
    step (same-step autoreset): the observation returned there is the new
    episode's first, and `infos["episode_metrics"]` holds the finished
    one's metrics. `specs` replays a spec file once instead of sampling."""

    metadata = {"render_modes": [], "autoreset_mode": AutoresetMode.SAME_STEP}

    def __init__(
        self,
        num_envs: int = 16,
        scenes=None,
        task: str = "pointnav",
        width: int = 64,
        height: int = 64,
        hfov: float = 79.0,
        pitch: float | None = None,
        depth: bool = False,
        drift_m=_core.TRAIN_DRIFT_M,
        drift_r=_core.TRAIN_DRIFT_R,
        disabled: int = 0,
        max_steps: int = 500,
        specs: str | os.PathLike | None = None,
        seed: int = 0,
        semantic: bool = False,
    ):
        self.num_envs = int(num_envs)
        self.scenes = os.fspath(scenes) if scenes is not None else _default_scenes()
        self._specs = None if specs is None else os.fspath(specs)
        self._kw = _nav_kwargs(task, width, height, hfov, pitch, depth, semantic, drift_m, drift_r, disabled, max_steps)
        self._core = self._make(seed)
        self.single_observation_space = _nav_space(task, int(width), int(height), bool(depth), bool(semantic))
        self.single_action_space = spaces.Discrete(_core.NUM_ACTIONS)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)

    def _make(self, seed: int):
        return _core.NavVecEnv(self.scenes, self.num_envs, seed=int(seed), specs=self._specs, **self._kw)

    def reset(self, *, seed=None, options=None):
        if seed is not None:
            self._core = self._make(seed if isinstance(seed, int) else seed[0])
        return self._core.reset(), {}

    def step(self, actions):
        a = np.asarray(actions, dtype=np.int64).reshape(-1).tolist()
        obs, rewards, terminated, truncated, raw = self._core.step(a)
        return obs, rewards, terminated, truncated, _vector_infos(raw)

    def close_extras(self, **kwargs):
        self._core = None


class ParticleVectorEnv(VectorEnv):
    """`num_envs` particle envs with same-step autoreset; the last
    observation of each episode that ended is in `infos["final_obs"]`."""

    metadata = {"render_modes": [], "autoreset_mode": AutoresetMode.SAME_STEP}

    def __init__(self, num_envs: int = 16, task: str = "pointnav", drift_deg: float | None = None, max_steps: int | None = None, seed: int = 0):
        self.num_envs = int(num_envs)
        self._args = (task, drift_deg, max_steps)
        self._core = _core.ParticleVecEnv(self.num_envs, task, drift_deg, max_steps, int(seed))
        d = self._core.obs_dim
        self.single_observation_space = spaces.Box(-np.inf, np.inf, (d,), np.float32)
        self.single_action_space = spaces.Discrete(_core.PARTICLE_NUM_ACTIONS)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)

    def reset(self, *, seed=None, options=None):
        if seed is not None:
            s = seed if isinstance(seed, int) else seed[0]
            self._core = _core.ParticleVecEnv(self.num_envs, *self._args, int(s))
        return self._core.reset(), {}

    def step(self, actions):
        a = np.asarray(actions, dtype=np.int64).reshape(-1).tolist()
        obs, rewards, terminated, truncated, raw = self._core.step(a)
        ended = np.logical_or(terminated, truncated)
        infos = {"delta": raw["delta"], "_delta": np.ones(self.num_envs, bool)}
        if ended.any():
            infos["final_obs"] = raw["final_obs"]
            infos["_final_obs"] = ended
        infos.update({k: v for k, v in _vector_infos({"episode": raw["episode"]}).items() if "episode" in k})
        return obs, rewards, terminated, truncated, infos

    def close_extras(self, **kwargs):
        self._core = None


def register_envs() -> None:
    """Registers the ids (once; importing `aap` calls it)."""
    ids = {
        "aap/PointNav-v0": ("aap.envs:NavEnv", "aap.envs:NavVectorEnv", {"task": "pointnav"}),
        "aap/ObjectNav-v0": ("aap.envs:NavEnv", "aap.envs:NavVectorEnv", {"task": "objectnav"}),
        "aap/ParticlePointNav-v0": ("aap.envs:ParticleEnv", "aap.envs:ParticleVectorEnv", {"task": "pointnav"}),
        "aap/ParticleObjectPush-v0": ("aap.envs:ParticleEnv", "aap.envs:ParticleVectorEnv", {"task": "objectpush"}),
    }
    for env_id, (entry, vector, kwargs) in ids.items():
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point=entry, vector_entry_point=vector, kwargs=kwargs)
