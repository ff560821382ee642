"""raed batches as JAX arrays.

``as_arrays(batch)`` puts every array of the batch on a JAX device (the
default one, or ``device=``) with ``jax.device_put``: one copy from the
shared-memory batch into the device's buffer, so the JAX arrays stay valid
after the batch is released, and the batch can go back to the daemon as
soon as they exist. On the CPU, ``jax.dlpack.from_dlpack`` would avoid
that copy, but the result would then alias memory the daemon reuses once
the batch is released: use it only while the batch lives.

Unless ``jax_enable_x64`` is on, JAX keeps 32-bit values only: float64
fields arrive as float32 (JAX's rule), and 64-bit integer fields (the
items' ``key``, which priority updates send back) stay numpy ``int64``
arrays (a copy), since JAX would cut them to 32 bits.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import jax
import numpy as np

from .core import Batch


def as_arrays(batch: Batch | Mapping[str, np.ndarray], device: Any = None, *, nested: bool = False) -> dict[str, Any]:
    """Every array of ``batch`` as a ``jax.Array`` on ``device`` (a
    ``jax.Device`` or a platform name such as ``"cpu"``, ``"gpu"``; default:
    JAX's default device), one copy each, issued together. With
    ``nested``, ``obs/F`` becomes ``out["obs"]["F"]`` (a pytree)."""
    if isinstance(device, str):
        device = jax.devices(device)[0]
    x64 = bool(jax.config.jax_enable_x64)
    keep = [k for k in batch.keys() if not x64 and batch[k].dtype.kind in "iu" and batch[k].dtype.itemsize == 8]
    names = [k for k in batch.keys() if k not in keep]
    # To an accelerator, device_put is the one copy. On the CPU, JAX may
    # alias a host array instead of copying it: there the one copy is
    # np.array's, so that no JAX buffer ever aliases the shared memory.
    platform = device.platform if device is not None else jax.default_backend()
    host = (lambda a: np.array(a, copy=True)) if platform == "cpu" else (lambda a: a)
    arrays = jax.device_put([host(batch[k]) for k in names], device)
    pairs = list(zip(names, arrays)) + [(k, np.array(batch[k], copy=True)) for k in keep]
    out: dict[str, Any] = {}
    for k, a in pairs:
        if nested and "/" in k:
            d = out
            parts = k.split("/")
            for p in parts[:-1]:
                d = d.setdefault(p, {})
            d[parts[-1]] = a
        else:
            out[k] = a
    return out
