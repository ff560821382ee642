"""Publish every step of a ``dm_env.Environment`` to a raed experiment.

    env = raed.dm_env.Publish(env, client, "walk-1", create=True)
    ts = env.reset()
    while not ts.last():
        ts = env.step(action)

Step t holds the observation of time step t, the action taken there, and
the reward and discount of time step t+1 (dm_env's convention puts them on
the next time step). At ``last()`` the final observation is appended and
the episode ends terminal when its discount is 0, else truncated.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import dm_env
import numpy as np

from .core import Client, Writer, dtype_name


def _fields(spec: Any, name: str) -> dict[str, tuple[Any, tuple[int, ...]]]:
    if isinstance(spec, dm_env.specs.Array):
        return {name: (dtype_name(spec.dtype), tuple(spec.shape))}
    if isinstance(spec, Mapping):
        out: dict[str, tuple[Any, tuple[int, ...]]] = {}
        for k, s in spec.items():
            out.update(_fields(s, k))
        return out
    raise TypeError(f"spec {spec!r}: use dm_env.specs arrays or a mapping of them")


def schema_of(env: dm_env.Environment) -> dict[str, Any]:
    """Observation fields (``observation`` or the spec's keys), ``action``
    and ``reward`` (its shape) of an environment's specs."""
    fields = _fields(env.observation_spec(), "observation")
    action = _fields(env.action_spec(), "action")
    if len(action) != 1:
        raise TypeError("a nested action spec has no single raed action column")
    fields["action"] = next(iter(action.values()))
    fields["reward"] = tuple(env.reward_spec().shape)
    return fields


class Publish(dm_env.Environment):
    """Wraps an environment; every step goes to ``experiment``."""

    def __init__(self, env: dm_env.Environment, client: Client, experiment: str, *, create: bool = False, **create_options: Any):
        self._env = env
        schema = schema_of(env)
        if create:
            names = {e.get("name") for e in client.experiments()}
            if experiment not in names:
                client.create_experiment(experiment, schema, **create_options)
        self.writer: Writer = client.writer(experiment)
        self._obs_names = [n for n, _, _ in self.writer.columns if n not in ("action", "reward", "discount")]
        self._obs: Any = None

    def _obs_fields(self, obs: Any) -> dict[str, Any]:
        if isinstance(obs, Mapping):
            return {k: obs[k] for k in self._obs_names}
        return {self._obs_names[0]: obs}

    def reset(self) -> dm_env.TimeStep:
        if self._obs is not None:
            self.writer.append(self._obs_fields(self._obs))
            self.writer.end_episode(terminal=False)
        ts = self._env.reset()
        self._obs = ts.observation
        return ts

    def step(self, action: Any) -> dm_env.TimeStep:
        if self._obs is None:
            return self.reset()
        ts = self._env.step(action)
        discount = np.float32(1.0 if ts.discount is None else ts.discount)
        self.writer.append(self._obs_fields(self._obs), action=action, reward=np.asarray(ts.reward if ts.reward is not None else 0.0, np.float32), discount=discount)
        self._obs = ts.observation
        if ts.last():
            self.writer.append(self._obs_fields(self._obs))
            self.writer.end_episode(terminal=float(discount) == 0.0)
            self._obs = None
        return ts

    def observation_spec(self):
        return self._env.observation_spec()

    def action_spec(self):
        return self._env.action_spec()

    def reward_spec(self):
        return self._env.reward_spec()

    def discount_spec(self):
        return self._env.discount_spec()

    def close(self) -> None:
        if self._obs is not None:
            self.writer.append(self._obs_fields(self._obs))
            self.writer.end_episode(terminal=False)
            self._obs = None
        self.writer.close()
        self._env.close()
