"""Export a policy to the actors' portable MLP format (``RAEDMLP1``), so
Rust ``rae-actor`` processes act with a Python learner's policy
(``--policy FILE``, or live from the params channel with ``--policy
params``).

The format: 8 bytes ``RAEDMLP1``, a u32 (little endian) header length, the
JSON header ``{"fields": [...], "layers": [[in, out, act], ...], "head":
...}``, then per layer its weights (row-major ``[out][in]``) and biases as
little-endian f32. The input is the listed observation fields,
concatenated in order. Heads: ``clip`` (outputs clipped to the action
bounds), ``tanh`` (tanh, scaled to the bounds), ``tanh_gaussian`` (``2A``
outputs: mean and log std; actors sample when training and take
tanh(mean) when evaluating), or ``("mixture", K)``.
"""

from __future__ import annotations

import json
import struct
from collections.abc import Sequence
from typing import Any

import numpy as np

MAGIC = b"RAEDMLP1"
ACTIVATIONS = ("linear", "relu", "elu", "tanh")


def _head(head: Any) -> Any:
    if isinstance(head, tuple) and head[0] == "mixture":
        return {"mixture": {"components": int(head[1])}}
    if head in ("clip", "tanh", "tanh_gaussian"):
        return head
    raise ValueError(f"head {head!r}: use clip, tanh, tanh_gaussian or ('mixture', K)")


def _layers_of_torch(module: Any) -> list[tuple[np.ndarray, np.ndarray, str]]:
    import torch.nn as nn

    names = {nn.ReLU: "relu", nn.ELU: "elu", nn.Tanh: "tanh", nn.Identity: "linear"}
    mods = list(module) if isinstance(module, nn.Sequential) else [module]
    layers: list[tuple[np.ndarray, np.ndarray, str]] = []
    for m in mods:
        if isinstance(m, nn.Linear):
            w = m.weight.detach().cpu().numpy()
            b = m.bias.detach().cpu().numpy() if m.bias is not None else np.zeros(w.shape[0], np.float32)
            layers.append((w, b, "linear"))
        elif type(m) in names:
            if not layers or layers[-1][2] != "linear":
                raise ValueError(f"{type(m).__name__} must follow a Linear layer")
            if isinstance(m, nn.ELU) and m.alpha != 1.0:
                raise ValueError("the actors' ELU has alpha 1")
            w, b, _ = layers[-1]
            layers[-1] = (w, b, names[type(m)])
        else:
            raise ValueError(f"{type(m).__name__}: the portable format has Linear layers and ReLU, ELU, Tanh activations")
    return layers


def export_mlp(policy: Any, fields: Sequence[str], head: Any = "tanh") -> bytes:
    """The portable bytes of ``policy``: a ``torch.nn.Sequential`` of
    ``Linear`` layers and ``ReLU``/``ELU``/``Tanh`` activations, or a list
    of ``(weights [out, in], biases [out], activation)``. ``fields``: the
    observation fields its input concatenates, in order."""
    layers = policy if isinstance(policy, (list, tuple)) else _layers_of_torch(policy)
    if not layers:
        raise ValueError("a policy needs at least one layer")
    header_layers, blobs = [], []
    prev = None
    for w, b, act in layers:
        w = np.asarray(w, dtype=np.float32)
        b = np.asarray(b, dtype=np.float32).reshape(-1)
        if w.ndim != 2 or w.shape[0] != b.shape[0]:
            raise ValueError(f"a layer of weights {w.shape} and biases {b.shape}")
        if prev is not None and w.shape[1] != prev:
            raise ValueError(f"a layer takes {w.shape[1]} inputs after a layer of {prev} outputs")
        if act not in ACTIVATIONS:
            raise ValueError(f"activation {act!r}: use one of {ACTIVATIONS}")
        if not (np.isfinite(w).all() and np.isfinite(b).all()):
            raise ValueError("a parameter is not finite")
        header_layers.append([int(w.shape[1]), int(w.shape[0]), act])
        blobs += [np.ascontiguousarray(w, "<f4").tobytes(), np.ascontiguousarray(b, "<f4").tobytes()]
        prev = w.shape[0]
    header = json.dumps({"fields": list(fields), "layers": header_layers, "head": _head(head)}, separators=(",", ":")).encode()
    return MAGIC + struct.pack("<I", len(header)) + header + b"".join(blobs)
