"""Publish every step of a Gymnasium environment to a raed experiment.

    env = raed.gym.Publish(gymnasium.make("Pendulum-v1"), client, "pendulum-1", create=True)
    obs, info = env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())

Step t of the archive holds the observation before action t, the action,
the reward that followed, and discount 0 if that action ended the episode
in a terminal state (else 1). When an episode ends (``terminated`` or
``truncated``), its final observation is appended as a last step and the
episode ends terminal or truncated; a ``reset`` (or ``close``) in the
middle of an episode ends it truncated at the current observation.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import gymnasium
import numpy as np

from .core import Client, Writer, dtype_name


def _fields(space: gymnasium.Space, name: str) -> dict[str, tuple[Any, tuple[int, ...]]]:
    if isinstance(space, gymnasium.spaces.Box):
        return {name: (dtype_name(space.dtype), tuple(space.shape))}
    if isinstance(space, gymnasium.spaces.Discrete):
        return {name: ("i64", ())}
    if isinstance(space, gymnasium.spaces.MultiDiscrete):
        return {name: ("i64", tuple(space.shape))}
    if isinstance(space, gymnasium.spaces.MultiBinary):
        return {name: ("i8", tuple(np.atleast_1d(space.n)))}
    if isinstance(space, gymnasium.spaces.Dict):
        out: dict[str, tuple[Any, tuple[int, ...]]] = {}
        for k, s in space.spaces.items():
            out.update(_fields(s, k if name == "observation" else f"{name}_{k}"))
        return out
    raise TypeError(f"{type(space).__name__} spaces have no raed column; use Box, Discrete, MultiDiscrete, MultiBinary or a Dict of them")


def schema_of(env: gymnasium.Env) -> dict[str, Any]:
    """The schema of an environment's spaces: observation fields
    (``observation``, or one per key of a Dict space), ``action``."""
    fields = _fields(env.observation_space, "observation")
    action = _fields(env.action_space, "action")
    if len(action) != 1:
        raise TypeError("a Dict action space has no single raed action column")
    fields["action"] = next(iter(action.values()))
    return fields


class Publish(gymnasium.Wrapper):
    """A wrapper that publishes every step to ``experiment`` through its own
    writer. ``create=True`` creates the experiment (online only) with the
    environment's schema if it does not exist."""

    def __init__(self, env: gymnasium.Env, client: Client, experiment: str, *, create: bool = False, **create_options: Any):
        super().__init__(env)
        self._schema = schema_of(env)
        if create and experiment not in {e.get("name") for e in _experiments(client)}:
            client.create_experiment(experiment, self._schema, **create_options)
        self.writer: Writer = client.writer(experiment)
        self._obs_names = [n for n, _, _ in self.writer.columns if n not in ("action", "reward", "discount")]
        self._obs: Any = None
        self.episodes = 0

    def _obs_fields(self, obs: Any) -> dict[str, Any]:
        if isinstance(obs, Mapping):
            return {k: obs[k] for k in self._obs_names}
        return {self._obs_names[0]: obs}

    def _end(self, terminal: bool) -> None:
        self.writer.append(self._obs_fields(self._obs))
        self.writer.end_episode(terminal=terminal)
        self._obs = None
        self.episodes += 1

    def reset(self, **kw: Any):
        if self._obs is not None:
            self._end(terminal=False)
        obs, info = self.env.reset(**kw)
        self._obs = obs
        return obs, info

    def step(self, action: Any):
        if self._obs is None:
            raise RuntimeError("step() before reset()")
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.writer.append(self._obs_fields(self._obs), action=action, reward=np.float32(reward), discount=np.float32(0.0 if terminated else 1.0))
        self._obs = obs
        if terminated or truncated:
            self._end(terminal=bool(terminated))
        return obs, reward, terminated, truncated, info

    def close(self) -> None:
        if self._obs is not None:
            self._end(terminal=False)
        self.writer.close()
        super().close()


def _experiments(client: Client) -> list[dict[str, Any]]:
    v = client.experiments()
    return v if isinstance(v, list) else v.get("experiments", [])
