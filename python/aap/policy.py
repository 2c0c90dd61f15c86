"""A trained checkpoint acting in a Python loop."""

from __future__ import annotations

import os

import numpy as np

from . import _core


class Policy:
    """`Policy.load(checkpoint)`, then per episode `reset()` and per step
    `act(obs) -> action`; the recurrent state is kept between calls.

    The checkpoint folder is any `aap train` / `aap bc` / `aap export`
    output (`model.json`, `model.safetensors`, `env.json`). Actions are
    sampled from the policy's softmax as `aap eval` does, seeded by `seed`,
    from `softmax(logits / temperature)` (`aap eval --temperature`);
    `greedy=True` takes the most likely action.
    """

    def __init__(self, core: _core.Policy, path: str):
        self._core = core
        self.path = path

    @classmethod
    def load(
        cls,
        checkpoint: str | os.PathLike,
        greedy: bool = False,
        seed: int = 0,
        temperature: float = 1.0,
    ) -> "Policy":
        path = os.fspath(checkpoint)
        return cls(_core.Policy.load(path, greedy=greedy, seed=seed, temperature=temperature), path)

    @property
    def model(self) -> str:
        """The model's name: "aap", "embclip", ..."""
        return self._core.model

    @property
    def env_kwargs(self) -> dict:
        """The env it was trained in, as keyword arguments: for a navigation
        policy `task`, `width`, `height`, `hfov`, `pitch` (its camera looks
        down this many degrees) and `max_steps`, so
        `aap.NavEnv(scenes, **policy.env_kwargs)` or
        `gym.make("aap/PointNav-v0", **policy.env_kwargs)` renders the frames
        it was trained on; for a particle policy `task` and `max_steps`
        (`ParticleEnv`). A camera the Python envs cannot build (another
        eye height, near or far plane) raises `ValueError` naming it."""
        return dict(self._core.env_kwargs)

    def reset(self, seed: int | None = None) -> None:
        """Call at every episode's start."""
        self._core.reset(seed)

    def act(self, obs, info: dict | None = None) -> int:
        """The action for `obs` (a navigation dict, or a particle vector;
        for particle models pass the env's last `info` so `delta` reaches
        the models that adapt from it)."""
        delta = None
        if info is not None and "delta" in info and not isinstance(obs, dict):
            delta = [float(x) for x in np.asarray(info["delta"]).reshape(-1)]
        return int(self._core.act(obs, delta))

    def __repr__(self) -> str:
        return f"Policy({self.model!r}, {self.path!r})"
