"""JAX on raed batches: the arrays' values and dtypes, a pytree layout,
and arrays that outlive their batch (one copy, never an alias of the
shared memory the daemon reuses)."""

import gc

import numpy as np
import pytest

jax = pytest.importorskip("jax", reason="JAX is installed by scripts/setup.sh (Minari's DataCollector needs it)")

import raed  # noqa: E402
import raed.jax  # noqa: E402

from test_torch import SCHEMA, fill  # noqa: E402


def test_jax_arrays_equal_the_batch_and_outlive_it(daemon):
    c = daemon.client()
    c.create_experiment("j", SCHEMA)
    fill(c, "j")
    s = c.stream("j", batch_size=32, n=1, gamma=1.0, prefetch=1)
    b = s.next()
    want = {k: np.array(v, copy=True) for k, v in b.items()}
    out = raed.jax.as_arrays(b)
    assert set(out) == set(want)
    # 64-bit keys stay numpy int64 (JAX without x64 would cut them).
    assert isinstance(out["key"], np.ndarray) and out["key"].dtype == np.int64
    for k, v in want.items():
        assert out[k].dtype == v.dtype and out[k].shape == v.shape, k
        np.testing.assert_array_equal(np.asarray(out[k]), v)
        if isinstance(out[k], np.ndarray):
            assert not np.shares_memory(out[k], b[k])
            continue
        ptr = out[k].unsafe_buffer_pointer()
        a = b[k].__array_interface__["data"][0]
        assert not (a <= ptr < a + max(v.nbytes, 1)), f"{k} aliases the shared-memory batch"
    tree = raed.jax.as_arrays(b, nested=True)
    np.testing.assert_array_equal(np.asarray(tree["obs"]["observation"]), want["obs/observation"])
    # Release the batch and draw more: the daemon reuses its memory, the
    # JAX arrays keep their values.
    del b
    gc.collect()
    for _ in range(4):
        s.next()
    for k, v in want.items():
        np.testing.assert_array_equal(np.asarray(out[k]), v)
    # A jitted update takes them as they are.
    loss = jax.jit(lambda o, r: ((o.sum(-1) - r) ** 2).mean())(out["obs/observation"], out["reward"])
    assert np.isfinite(float(loss))
