"""raed batches as torch tensors.

On the CPU, ``as_tensors(batch)`` shares the batch's shared memory (no
copy; ``torch.from_numpy``). The memory is the daemon's and read-only to
this process: do not write into these tensors (clone first), and keep the
batch's arrays or tensors only as long as you need them, since each live
batch holds one of the stream's response slots. With ``device=`` (e.g.
``"cuda"``) each array is copied once, straight to the device.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch

from .core import Batch


def _cpu(a: np.ndarray) -> torch.Tensor:
    with warnings.catch_warnings():
        # torch warns that it cannot mark the tensor read-only.
        warnings.simplefilter("ignore", UserWarning)
        return torch.from_numpy(a)


def as_tensors(batch: Batch | Mapping[str, np.ndarray], device: str | torch.device | None = None, *, copy: bool = False, non_blocking: bool = False) -> dict[str, torch.Tensor]:
    """Every array of ``batch`` as a tensor: zero-copy on the CPU (unless
    ``copy``), one copy to any other ``device``."""
    dev = torch.device(device) if device is not None else torch.device("cpu")
    out = {}
    for k, a in batch.items():
        t = _cpu(a)
        if dev.type != "cpu":
            t = t.to(dev, non_blocking=non_blocking)
        elif copy:
            t = t.clone()
        out[k] = t
    return out


def as_tensordict(batch: Batch, device: str | torch.device | None = None, *, copy: bool = False) -> Any:
    """The batch as a ``tensordict.TensorDict`` of batch size ``[B]``, with
    ``obs/F`` as the nested key ``("obs", "F")`` (needs tensordict)."""
    from tensordict import TensorDict

    nested: dict[str, Any] = {}
    for k, t in as_tensors(batch, device, copy=copy).items():
        parts = k.split("/")
        d = nested
        for p in parts[:-1]:
            d = d.setdefault(p, {})
        d[parts[-1]] = t
    return TensorDict(nested, batch_size=[batch.size], device=device)
