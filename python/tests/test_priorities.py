"""Prioritized replay and FIFO from Python: selectors by name, IS weights
and probabilities in the batch, priority updates that change what is
drawn, and the daemon's count of what it applied and dropped."""

import time

import numpy as np
import pytest

import raed

SCHEMA = "obs:f32[3];action:f32[1]"


def write(w, episodes, length):
    for e in range(episodes):
        for t in range(length):
            w.append({"obs": np.full(3, e * 1000 + t, np.float32), "action": np.zeros(1, np.float32), "reward": np.float32(t), "discount": np.float32(1)})
        w.end_episode(terminal=False)


def prior_and_main(c, prior_episodes):
    """An archived experiment "prior" of 11-step episodes, and "per"
    replaying it at 1/2 with one episode of its own."""
    c.create_experiment("prior", SCHEMA)
    with c.writer("prior") as w:
        write(w, episodes=prior_episodes, length=11)
    c.close_experiment("prior")
    c.create_experiment("per", SCHEMA, offline="names:prior", ratio="1/2")
    with c.writer("per") as w:
        write(w, episodes=1, length=11)


def stream_status(c, exp, sid):
    e = next(e for e in c.status()["experiments"] if e["name"] == exp)
    return next(s for s in e["streams"] if s["id"] == sid)


def test_updates_steer_prioritized_draws(daemon):
    c = daemon.client()
    prior_and_main(c, prior_episodes=1)  # keys 0..9 start 1-step items
    s = c.stream("per", batch_size=64, n=1, selector="prioritized:alpha=1,beta=0.5", prefetch=1)
    b = s.next()
    assert b.weight is not None and b.prob is not None
    assert b.weight.dtype == np.float32 and b.weight.max() == 1.0 and (b.weight > 0).all()
    # All at the initial priority: uniform within each side.
    assert np.allclose(b.prob, 0.1)
    # Offline key 4 to priority 9: P = 9 / (9 + 9) on the offline side.
    s.update_priorities(np.array([1], np.int32), np.array([4]), np.array([9.0]))
    assert s.pending_updates == 1
    hits = n = 0
    for _ in range(40):
        b = s.next()
        off, on = b.split()
        # The first batch after the update was requested before it (prefetch 1).
        if b.index >= 2:
            assert np.allclose(off["prob"][off["key"] == 4], 0.5) and np.allclose(off["prob"][off["key"] != 4], 0.5 / 9)
            hits += int((off["key"] == 4).sum())
            n += len(off["key"])
        assert np.allclose(on["prob"], 0.1)
    assert s.pending_updates == 0
    share = hits / n
    assert abs(share - 0.5) < 4 * (0.25 / n) ** 0.5, share
    # Torch tensors and stale or unknown keys are accepted; the daemon counts them.
    torch = pytest.importorskip("torch")
    s.update_priorities(torch.tensor([0, 0, 7]), torch.tensor([3, 10**9, 3]), torch.tensor([1.0, 1.0, 1.0]))
    s.update_priorities([0], [2], [float("nan")])
    s.next()  # sends them with the next request
    deadline = time.monotonic() + 30
    while True:
        st = stream_status(c, "per", s.info["id"])
        p = st["priorities"]
        if p["updates"] + p["stale"] + p["unknown"] + p["invalid"] >= 5 or time.monotonic() > deadline:
            break
        time.sleep(0.01)
    assert st["selectors"]["online"].startswith("prioritized") and p["bytes"] > 0
    assert (p["updates"], p["stale"], p["unknown"], p["invalid"]) == (2, 1, 1, 1), p
    with pytest.raises(raed.RaedError):
        s.update_priorities([0, 0], [1], [1.0])
    pytest.importorskip("torchrl")
    from raed.torchrl import to_tensordict

    b = s.next()
    td = to_tensordict(b)
    assert torch.equal(td["_weight"], torch.from_numpy(b.weight.copy()))


def test_fifo_serves_each_online_item_once_in_order(daemon):
    c = daemon.client()
    c.create_experiment("fifo", SCHEMA, max_wait_ms=200)
    with c.writer("fifo") as w:
        write(w, episodes=3, length=9)  # 8 items per episode: 24
    s = c.stream("fifo", batch_size=6, n=1, online_selector="fifo", timeout=2.0)
    keys = np.concatenate([s.next()["key"].copy() for _ in range(4)])
    assert keys.tolist() == [k for k in range(27) if k % 9 != 8]
    with pytest.raises(raed.NoBatchError, match="FIFO"):
        s.next()  # every item was served


def test_bad_selectors_are_refused_by_name(daemon):
    c = daemon.client()
    c.create_experiment("x", SCHEMA)
    for bad in ["median", "prioritized:alpha=-1", "fifo:x=1"]:
        with pytest.raises(ValueError, match="selector"):
            c.stream("x", selector=bad)
    with pytest.raises(raed.RaedError, match="offline side"):
        c.stream("x", offline_selector="fifo")


def test_priorities_save_and_restore(daemon, tmp_path):
    c = daemon.client()
    prior_and_main(c, prior_episodes=2)
    s = c.stream("per", batch_size=16, n=1, selector="prioritized", prefetch=1)
    b = s.next()
    s.update_priorities(b.source, b.key, np.arange(16, dtype=np.float32) + 1)
    s.next()
    s.next()
    path = tmp_path / "prio.bin"
    assert s.save_priorities(path) == path.stat().st_size > 0
    r = c.stream("per", batch_size=16, n=1, selector="prioritized", priorities=path)
    assert r.info["priorities_restored"]["online"] == "restored"
    bad = tmp_path / "bad.bin"
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 1
    bad.write_bytes(bytes(data))
    with pytest.raises(raed.RaedError, match="checksum"):
        c.stream("per", batch_size=16, n=1, selector="prioritized", priorities=bad)
