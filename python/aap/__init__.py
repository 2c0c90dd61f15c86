"""aap: navigation agents that stay robust when their actions drift.

Python bindings of the Rust workspace: Gymnasium environments (visual
PointNav / ObjectNav in procedural houses, the particle PointNav /
ObjectPush), the parquet datasets, and trained policies.

    import gymnasium as gym, aap
    policy = aap.Policy.load(aap.shipped("aap_pointnav"))
    env = gym.make("aap/PointNav-v0", **policy.env_kwargs)   # its camera
    obs, info = env.reset(seed=0)
    action = policy.act(obs)
"""

from __future__ import annotations

import os

from . import _core
from ._core import NUM_ACTIONS, OBJECTNAV_CATEGORIES
from .dataset import Dataset
from .envs import (
    NavEnv,
    NavVectorEnv,
    ParticleEnv,
    ParticleVectorEnv,
    register_envs,
)
from .policy import Policy

__all__ = [
    "NUM_ACTIONS",
    "OBJECTNAV_CATEGORIES",
    "Dataset",
    "NavEnv",
    "NavVectorEnv",
    "ParticleEnv",
    "ParticleVectorEnv",
    "Policy",
    "assets",
    "shipped",
]


def assets() -> str:
    """The repository's `assets/` folder this package was built from
    (shipped houses, configs, checkpoints); `AAP_ASSETS` overrides it."""
    return os.environ.get("AAP_ASSETS", os.path.normpath(_core.ASSETS))


def shipped(name: str) -> str:
    """The folder of a shipped checkpoint, e.g. `shipped("aap_pointnav")`."""
    path = os.path.join(assets(), "checkpoints", name)
    if not os.path.isdir(path):
        have = sorted(os.listdir(os.path.join(assets(), "checkpoints")))
        raise FileNotFoundError(f"no shipped checkpoint {name!r} in {assets()}; there are {have}")
    return path


register_envs()
