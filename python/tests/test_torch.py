"""torch and TorchRL on raed batches: no copy on the CPU, TorchRL's layout,
and TorchRL's own SAC loop on a raed stream."""

import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="PyTorch is installed by scripts/setup.sh --test")

import raed  # noqa: E402
import raed.torch  # noqa: E402

SCHEMA = "observation:f32[3];action:f32[1]"


def fill(c, name, episodes=4, length=50):
    with c.writer(name) as w:
        for e in range(episodes):
            for t in range(length):
                w.append(observation=np.full(3, t, np.float32), action=[t / 100], reward=float(t), discount=0.0 if t == length - 1 else 1.0)
            w.append(observation=np.full(3, length, np.float32))
            w.end_episode(terminal=True)


def test_tensors_share_the_batch_memory_and_copy_once_on_request(daemon):
    c = daemon.client()
    c.create_experiment("t", SCHEMA)
    fill(c, "t")
    b = c.stream("t", batch_size=32, n=1, gamma=1.0).next()
    t = raed.torch.as_tensors(b)
    for k, a in b.items():
        assert t[k].data_ptr() == a.__array_interface__["data"][0], k
        assert tuple(t[k].shape) == a.shape
    # DLPack works on the read-only views too, without a copy.
    d = torch.from_dlpack(b["obs/observation"])
    assert d.data_ptr() == b["obs/observation"].__array_interface__["data"][0]
    copied = raed.torch.as_tensors(b, copy=True)
    assert copied["action"].data_ptr() != t["action"].data_ptr()
    assert torch.equal(copied["action"], t["action"])


def test_torchrl_layout(daemon):
    pytest.importorskip("torchrl")
    import raed.torchrl

    c = daemon.client()
    c.create_experiment("l", SCHEMA)
    fill(c, "l")
    td = raed.torchrl.sample(c.stream("l", batch_size=64, n=1, gamma=1.0))
    assert td.batch_size == torch.Size([64])
    obs, nxt = td["observation"], td["next", "observation"]
    assert torch.equal(nxt[:, 0], obs[:, 0] + 1), "next observation is one step on"
    assert torch.equal(td["next", "reward"][:, 0], obs[:, 0]), "the reward of step t is t here"
    assert torch.equal(td["next", "terminated"][:, 0], obs[:, 0] == 49)
    assert torch.allclose(td["action"][:, 0], obs[:, 0] / 100)


def test_torchrl_sac_loop_on_a_raed_stream(daemon):
    pytest.importorskip("torchrl")
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))
    import torchrl_swap

    losses = torchrl_swap.main(["--root", str(daemon.root), "--updates", "60", "--warmup", "300"])
    assert len(losses) == 60 and np.isfinite(losses).all()
