"""Steps from Python writers reach Python learners through the real daemon,
every dtype and shape intact, without a copy on the learner's side."""

import json
import socket
import subprocess
import sys
import threading

import numpy as np
import pytest

import raed
from conftest import Daemon

# One observation field per dtype, of several ranks; an f64 action and a
# vector reward so those columns are not only f32 either.
FIELDS = {
    "a_u8": ("u8", (2, 3, 3)),
    "b_i8": ("i8", (5,)),
    "c_u16": ("u16", ()),
    "d_i16": ("i16", (2, 2)),
    "e_i32": ("i32", (3,)),
    "f_i64": ("i64", ()),
    "g_f32": ("f32", (4,)),
    "h_f64": ("f64", (1, 2)),
}
SCHEMA = {**FIELDS, "action": ("f64", (2,)), "reward": (2,)}


def value(name, dtype, shape, g):
    """The value of field `name` at global step g: distinct per step and
    element, in range of the dtype."""
    n = int(np.prod(shape, dtype=np.int64))
    base = (g * 7 + np.arange(n) + sum(map(ord, name))) % 100
    if np.dtype(dtype).kind in "iu":
        v = base.astype(np.int64)
        if np.dtype(dtype).kind == "i":
            v = v - 50
    else:
        v = base.astype(np.float64) * 0.25 - 3.0 + 1e-3
    return v.astype(dtype).reshape(shape)


def step_values(writer, g):
    out = {}
    for name, dtype, shape in writer.columns:
        if name == "discount":
            out[name] = np.float32(0.5 + (g % 2) * 0.5)
        else:
            out[name] = value(name, dtype, shape, g)
    return out


def write_episodes(w, episodes, length, start=0, in_place_every=0):
    g = start
    for e in range(episodes):
        for t in range(length):
            vals = step_values(w, g)
            if in_place_every and g % in_place_every == 0:
                s = w.step()
                for k, v in vals.items():
                    s[k][...] = v
            else:
                w.append(vals)
            g += 1
        w.end_episode(terminal=(e % 2 == 0))
    return g


def test_every_dtype_and_shape_round_trips(daemon):
    c = daemon.client()
    c.create_experiment("rt", SCHEMA, ring_capacity=10_000)
    with c.writer("rt") as w:
        assert [n for n, _, _ in w.columns] == [*FIELDS, "action", "reward", "discount"]
        steps = write_episodes(w, episodes=6, length=25, in_place_every=3)
    # One-step items: obs/F at key k is step k's value, next_obs/F step k+1's
    # (or the episode's last), action/reward/discount step k's.
    s = c.stream("rt", batch_size=64, n=1, gamma=1.0)
    seen = set()
    for _ in range(8):
        b = s.next()
        assert b.online == 64 and b.offline == 0
        for i, k in enumerate(b.key):
            k = int(k)
            seen.add(k)
            for name, (dtype, shape) in FIELDS.items():
                got = b[f"obs/{name}"][i]
                assert got.dtype == np.dtype(raed.core._DTYPES[dtype]) and got.shape == shape
                np.testing.assert_array_equal(got, value(name, raed.core._DTYPES[dtype], shape, k))
            np.testing.assert_array_equal(b["action"][i], value("action", np.float64, (2,), k))
            np.testing.assert_array_equal(b["reward"][i], value("reward", np.float32, (2,), k))
            assert b["source"][i] == 0
    assert len(seen) > 100 and max(seen) < steps


def test_arrays_are_read_only_views_of_the_shared_memory_batch(daemon):
    c = daemon.client()
    c.create_experiment("zc", SCHEMA)
    with c.writer("zc") as w:
        write_episodes(w, episodes=2, length=10)
    b = c.stream("zc", batch_size=16, n=3).next()
    lo, n = b.buffer_range()
    maps = open("/proc/self/maps").read().splitlines()

    def mapping_of(addr):
        for line in maps:
            span, perms, _, _, _, *path = line.split()
            a, z = (int(x, 16) for x in span.split("-"))
            if a <= addr < z:
                return perms, " ".join(path)
        return None

    perms, path = mapping_of(lo)
    # The batch lies in the root's owner-only runtime directory on /dev/shm,
    # mapped read-only into this process.
    assert path.startswith("/dev/shm/raed-"), path
    assert "w" not in perms, perms
    for name, a in b.items():
        addr = a.__array_interface__["data"][0]
        assert lo <= addr and addr + a.nbytes <= lo + n, name
        assert not a.flags.writeable and not a.flags.owndata, name
        assert a.base is b._b, name
        with pytest.raises(ValueError):
            a.flat[0] = 0
        with pytest.raises(ValueError):
            a.setflags(write=True)


def test_offline_share_is_exact(daemon):
    c = daemon.client()
    c.create_experiment("prior", SCHEMA)
    with c.writer("prior") as w:
        write_episodes(w, episodes=4, length=30)
    c.close_experiment("prior")
    c.create_experiment("rae", SCHEMA, offline="names:prior", ratio="1/4")
    with c.writer("rae") as w:
        write_episodes(w, episodes=2, length=30, start=10_000)
    s = c.stream("rae", batch_size=40, n=2)
    prior = [a["id"] for a in c.archives()["archives"] if a["name"] == "prior"]
    assert s.archives == prior and len(prior) == 1
    for _ in range(10):
        b = s.next()
        assert (b.offline, b.online) == (10, 30)
        off, on = b.split()
        assert (off["source"] == 1).all() and (on["source"] == 0).all()
        assert off["key"].max() < 120, "offline keys are steps of the prior archive"


LOCKSTEP_ACTOR = r"""
import sys, numpy as np, raed
sys.path.insert(0, sys.argv[3])
from test_roundtrip import write_episodes
c = raed.connect(sys.argv[1])
with c.writer(sys.argv[2]) as w:
    write_episodes(w, episodes=8, length=40)
"""


def lockstep_run(root, raed_daemon_cls):
    d = raed_daemon_cls(root)
    try:
        c = d.client()
        c.create_experiment("ls", SCHEMA, min_size=64, samples_per_insert=8.0, lockstep=True)
        here = str(__import__("pathlib").Path(__file__).parent)
        actor = subprocess.Popen([sys.executable, "-c", LOCKSTEP_ACTOR, str(root), "ls", here])
        s = c.stream("ls", batch_size=32, n=3, seed=7)
        digest = []
        for _ in range(20):
            b = s.next()
            digest.append(b["key"].tobytes() + b["obs/g_f32"].tobytes() + b["reward"].tobytes())
        s.close()
        actor.kill()
        actor.wait()
        return digest
    finally:
        d.stop()


def test_lockstep_streams_repeat_from_python(tmp_path):
    from conftest import Daemon

    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    one = lockstep_run(tmp_path / "a", Daemon)
    two = lockstep_run(tmp_path / "b", Daemon)
    assert one == two


def test_a_writer_and_a_learner_share_a_process(daemon):
    c = daemon.client()
    c.create_experiment("mt", SCHEMA, min_size=32, samples_per_insert=4.0, error_buffer=2000.0)
    got = []

    def learn():
        lc = raed.connect(daemon.root)
        for b in lc.stream("mt", batch_size=16, n=1, timeout=60):
            got.append(b.env_steps)
            if len(got) == 30:
                break

    t = threading.Thread(target=learn)
    t.start()
    with c.writer("mt") as w:
        write_episodes(w, episodes=10, length=50)
    t.join(60)
    assert not t.is_alive() and len(got) == 30
    assert got == sorted(got)


def test_sequences_and_frame_stacks(daemon):
    c = daemon.client()
    c.create_experiment("sq", SCHEMA)
    with c.writer("sq") as w:
        write_episodes(w, episodes=3, length=20)
    b = c.stream("sq", batch_size=8, sequence=4).next()
    assert b["obs/g_f32"].shape == (8, 4, 4) and b["flags"].shape == (8, 4)
    for i, k in enumerate(b.key):
        for t in range(4):
            np.testing.assert_array_equal(b["obs/g_f32"][i, t], value("g_f32", np.float32, (4,), int(k) + t))
    b = c.stream("sq", batch_size=8, n=1, frame_stack={"a_u8": 3}).next()
    assert b["obs/a_u8"].shape == (8, 3, 2, 3, 3) and b["obs/g_f32"].shape == (8, 4)
    for i, k in enumerate(b.key):
        np.testing.assert_array_equal(b["obs/a_u8"][i, 2], value("a_u8", np.uint8, (2, 3, 3), int(k)))


def test_append_copies_an_array_another_thread_rewrites_whole(daemon):
    """A thread rewriting the very array a writer appends never tears an
    archived step: the writer copies the array with the GIL held (only its
    wait for room in the chunk runs without it), and numpy's fill of 256
    elements holds the GIL too, so each step is one fill's values."""
    c = daemon.client()
    c.create_experiment("scribbled", {"x": ("f32", (256,)), "action": ("f32", (1,)), "reward": ()}, ring_capacity=50_000)
    x = np.zeros(256, np.float32)
    stop = threading.Event()

    def scribble():
        k = 0
        while not stop.is_set():
            x.fill(k)
            k = (k + 1) % 1000

    t = threading.Thread(target=scribble)
    t.start()
    try:
        with c.writer("scribbled") as w:
            for _ in range(40):
                for _ in range(250):
                    w.append(x=x)
                w.end_episode(terminal=False)
    finally:
        stop.set()
        t.join()
    c.close_experiment("scribbled")
    col = c.archive("scribbled").column("x")
    assert len(col) == 40 * 250
    torn = np.flatnonzero(col.min(axis=1) != col.max(axis=1))
    assert torn.size == 0, f"{torn.size} steps mix two fills, the first at step {torn[:1]}"
    assert len(np.unique(col[:, 0])) > 1, "the other thread never ran while the writer appended"


def test_every_dtype_round_trips_through_a_remote_daemon(root):
    """`raed.connect("tcp/HOST:PORT")`: the same client, writer, stream and
    params over the daemon's gateway (a real Zenoh session on loopback)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    at = f"tcp/127.0.0.1:{port}"
    d = Daemon(root, "--listen", at, "--insecure")
    try:
        c = raed.connect(at)
        c.create_experiment("far", SCHEMA, ring_capacity=10_000)
        with c.writer("far") as w:
            steps = write_episodes(w, episodes=4, length=25, in_place_every=3)
        s = c.stream("far", batch_size=64, n=1, gamma=1.0)
        for _ in range(4):
            b = s.next()
            assert b.online == 64 and b.offline == 0
            for i, k in enumerate(b.key):
                k = int(k)
                assert k < steps
                for name, (dtype, shape) in FIELDS.items():
                    np.testing.assert_array_equal(b[f"obs/{name}"][i], value(name, raed.core._DTYPES[dtype], shape, k))
        assert c.status()["remote"]["batches"] >= 4
        with pytest.raises(raed.RaedError, match="local clients only"):
            c.call("shutdown")
    finally:
        d.stop()
