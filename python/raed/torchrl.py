"""raed batches in TorchRL's layout, to replace ``ReplayBuffer.sample()`` /
``OfflineToOnlineReplayBuffer.sample()`` in an existing TorchRL loop.

    stream = raed.connect().stream("run-2", batch_size=256, n=1, gamma=1.0)
    ...
    batch = raed.torchrl.sample(stream)      # was: batch = rb.sample()
    loss_vals = loss_module(batch)

With one-step items (``n=1, gamma=1.0``) a batch is exactly TorchRL's
transition layout: ``observation``, ``action``, and under ``next``:
``observation``, ``reward`` ``[B, 1]``, ``done`` and ``terminated`` (the
step's discount is 0). TorchRL's loss applies its own gamma. With N-step
items the reward is the N-step return, ``next.observation`` the bootstrap
observation and ``steps_to_next_obs`` its distance; then set TorchRL's
value estimator's gamma to 1 and scale by the batch's ``discount``
yourself, or keep n=1. Observation fields are named as in the schema
(``obs_key`` maps a single field to TorchRL's ``observation``).
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDict  # noqa: F401  (re-exported for examples)

from .core import Batch, Stream
from .torch import as_tensors


def to_tensordict(batch: Batch, *, obs_key: str | None = "observation", device: Any = None, copy: bool = False) -> TensorDict:
    """A TensorDict of batch size ``[B]`` in TorchRL's transition layout.
    On the CPU without ``copy`` its tensors share the shared-memory batch
    (read-only: a loss that writes into its input needs ``copy=True``)."""
    t = as_tensors(batch, device, copy=copy)
    obs = {k[4:]: v for k, v in t.items() if k.startswith("obs/")}
    nxt = {k[9:]: v for k, v in t.items() if k.startswith("next_obs/")}
    if obs_key is not None and len(obs) == 1:
        (only,) = obs
        obs = {obs_key: obs.pop(only)}
        nxt = {obs_key: nxt.pop(only)}
    b = batch.size
    reward = t["reward"].reshape(b, -1)
    ended = (t["discount"] == 0).reshape(b, 1)
    return TensorDict(
        {
            **obs,
            "action": t["action"],
            "next": {**nxt, "reward": reward, "done": ended, "terminated": ended, "truncated": torch.zeros_like(ended)},
            "steps_to_next_obs": t["steps"].reshape(b, 1),
            "source": t["source"],
            "key": t["key"],
            # Prioritized streams: TorchRL's name for the IS weights.
            **({"_weight": t["weight"], "prob": t["prob"]} if "weight" in t else {}),
        },
        batch_size=[b],
        device=device,
    )


def sample(stream: Stream, **kw: Any) -> TensorDict:
    """The stream's next batch as a TorchRL TensorDict (``to_tensordict``)."""
    return to_tensordict(stream.next(), **kw)
