"""Every failure reaches Python as an exception carrying the reason; none
is a crash."""

import os
import signal
import subprocess
import sys
import textwrap
import threading
import time

import numpy as np
import pytest

import raed

SCHEMA = "x:f32[3];action:f32[1]"


def fill(c, name, episodes=3, length=20):
    with c.writer(name) as w:
        for e in range(episodes):
            for t in range(length):
                w.append(x=np.full(3, t, np.float32), action=[0.0], reward=1.0)
            w.append(x=np.zeros(3, np.float32))
            w.end_episode(terminal=True)


def test_no_daemon(root):
    with pytest.raises(raed.NoDaemonError, match="no raed daemon answers on"):
        raed.connect(root)
    # Nothing was made on the root by trying.
    assert list(root.iterdir()) == []


def test_unknown_experiment(daemon):
    c = daemon.client()
    with pytest.raises(raed.RefusedError, match="nope"):
        c.writer("nope")
    with pytest.raises(raed.RefusedError, match="nope"):
        c.stream("nope")
    with pytest.raises(raed.RefusedError, match="nope"):
        c.close_experiment("nope")


def test_schema_mismatch_and_bad_steps(daemon):
    c = daemon.client()
    c.create_experiment("a", SCHEMA)
    fill(c, "a")
    c.close_experiment("a")
    # Offline data of another schema: the daemon names the field.
    with pytest.raises(raed.RefusedError) as e:
        c.create_experiment("b", "x:f32[4];action:f32[1]", offline="names:a")
    print(e.value)
    assert "`x`" in str(e.value) or "x:" in str(e.value) or "field x" in str(e.value), str(e.value)
    with pytest.raises(ValueError, match="unknown dtype"):
        c.create_experiment("c", "x:f99[4];action:f32[1]")
    c.create_experiment("d", SCHEMA, max_wait_ms=300)
    with c.writer("d") as w:
        with pytest.raises(ValueError, match="shape"):
            w.append(x=np.zeros(4, np.float32), action=[0.0])
        with pytest.raises(ValueError, match="unknown fields"):
            w.append(x=np.zeros(3, np.float32), action=[0.0], y=1)
        with pytest.raises(ValueError, match="without field"):
            w.append(action=[0.0])
        with pytest.raises(ValueError, match="no episode in progress"):
            w.end_episode()
        w.append(x=np.zeros(3, np.float32))
        w.end_episode()
    # One step is no transition: the daemon says why there is no batch, and
    # the stream stays usable.
    s = c.stream("d", batch_size=4, n=1)
    with pytest.raises(raed.NoBatchError, match="no complete online item"):
        s.next()
    fill(c, "d")
    for _ in range(3):  # the requests in flight were answered before the fill
        try:
            b = s.next()
            break
        except raed.NoBatchError:
            pass
    with pytest.raises(KeyError):
        b["obs/y"]


def test_closed_stream_ends_iteration(daemon):
    c = daemon.client()
    c.create_experiment("e", SCHEMA)
    fill(c, "e")
    s = c.stream("e", batch_size=8, n=1)
    s.next()
    c.close_experiment("e")
    with pytest.raises(raed.StreamClosedError):
        for _ in range(100):
            s.next()
    # As an iterator it simply stops.
    c.create_experiment("f", SCHEMA)
    fill(c, "f")
    s = c.stream("f", batch_size=8, n=1)
    it = iter(s)
    next(it)
    c.close_experiment("f")
    assert sum(1 for _ in it) <= 16
    s.close()
    with pytest.raises(raed.StreamClosedError, match="closed"):
        s.next()


def test_ctrl_c_ends_a_wait_for_a_batch(daemon):
    # Ctrl-C while next() waits for data that is not there: KeyboardInterrupt
    # then, not a NoBatchError when the daemon's 10 s wait ends (before).
    # Pressed again every 0.3 s until next() gives way (one SIGINT in the
    # full suite once went unseen, cause unknown); the handler raises once
    # and swallows the rest. The stream goes on afterwards.
    c = daemon.client()
    c.create_experiment("sig", SCHEMA)
    s = c.stream("sig", batch_size=8, n=1, timeout=60)
    sent, seen, done = [], [], threading.Event()

    def handler(signum, frame):
        seen.append(time.monotonic())
        if len(seen) == 1:
            raise KeyboardInterrupt

    def press():
        while not done.wait(0.3):
            sent.append(time.monotonic())
            os.kill(os.getpid(), signal.SIGINT)

    old = signal.signal(signal.SIGINT, handler)
    threading.Thread(target=press, daemon=True).start()
    start = time.monotonic()
    try:
        with pytest.raises(KeyboardInterrupt):
            s.next()
    finally:
        done.set()
        signal.signal(signal.SIGINT, old)
    print(f"interrupted after {seen[0] - start:.2f} s, at SIGINT {len(sent)}")
    fill(c, "sig")
    for _ in range(20):
        try:
            b = s.next()
            break
        except raed.NoBatchError:
            continue
    assert b.size == 8
    s.close()


def test_writer_after_close(daemon):
    c = daemon.client()
    c.create_experiment("g", SCHEMA)
    w = c.writer("g")
    w.close()
    w.close()
    with pytest.raises(raed.RaedError, match="closed"):
        w.append(x=np.zeros(3, np.float32), action=[0.0])


def test_a_killed_daemon_is_noticed_mid_stream(daemon, monkeypatch):
    # Streams and writers wait this long for a new daemon (default 30 s).
    monkeypatch.setenv("RAED_RECONNECT_S", "1")
    c = daemon.client()
    c.create_experiment("k", SCHEMA, min_size=10_000, max_wait_ms=60_000)
    fill(c, "k", episodes=1)
    s = c.stream("k", batch_size=8, n=1, timeout=60)
    w = c.writer("k")
    daemon.kill()
    t = time.monotonic()
    with pytest.raises(raed.DaemonGoneError, match=f"pid {daemon.proc.pid}"):
        s.next()
    assert time.monotonic() - t < 10
    with pytest.raises(raed.DaemonGoneError):
        for _ in range(10_000):
            w.append(x=np.zeros(3, np.float32), action=[0.0])
    with pytest.raises(raed.RaedError):
        c.status()


USE_AFTER_RELEASE = textwrap.dedent(r"""
    import gc, sys, numpy as np, raed
    c = raed.connect(sys.argv[1])
    s = c.stream("u", batch_size=32, n=1)
    b = s.next()
    obs, key = b["obs/x"], b["key"]
    want = obs.copy()
    step = b.step() if hasattr(b, "step") else None
    del b
    gc.collect()
    # Many batches later, and after the stream is closed, the kept arrays
    # still hold their batch's memory: the same values, no crash.
    for _ in range(200):
        s.next()
    s.close()
    del s
    gc.collect()
    assert np.array_equal(obs, want), "a kept array changed"
    assert obs.sum() == want.sum() and key.shape == (32,)
    # A step view used after the writer moved on is read-only, not a write
    # into someone else's chunk.
    w = c.writer("u")
    st = w.step()
    st["x"][:] = 1.0
    view = st["x"]
    w.append(x=np.zeros(3, np.float32), action=[0.0])
    try:
        view[:] = 2.0
    except ValueError:
        print("retired")
    w.close()
    print("ok")
""")


def test_arrays_outlive_their_batch_and_stream_without_a_crash(daemon):
    c = daemon.client()
    c.create_experiment("u", SCHEMA)
    fill(c, "u")
    r = subprocess.run([sys.executable, "-c", USE_AFTER_RELEASE, str(daemon.root)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, f"exit {r.returncode} (a negative code is a signal): {r.stderr}"
    assert r.stdout.split() == ["retired", "ok"], r.stdout + r.stderr


def test_non_finite_rates_are_refused_before_sending(daemon):
    c = daemon.client()
    with pytest.raises(ValueError, match="finite"):
        c.create_experiment("n", SCHEMA, samples_per_insert=float("nan"))
    with pytest.raises(ValueError, match="timeout"):
        raed.Stream(c, "n", timeout=float("inf"))


def test_a_bad_value_is_refused_at_the_call_and_loses_nothing(daemon):
    # The writer checks each step by the daemon's rule (finite floats, a
    # discount in [0, 1]): the bad call raises, its step is not sent, and
    # the steps around it arrive whole.
    c = daemon.client()
    c.create_experiment("nan", SCHEMA)
    with c.writer("nan") as w:
        for t in range(5):
            w.append(x=np.full(3, t, np.float32), action=[0.0], reward=1.0)
        with pytest.raises(ValueError, match="reward.*not finite"):
            w.append(x=np.zeros(3, np.float32), action=[0.0], reward=float("nan"))
        with pytest.raises(ValueError, match="discount.*outside"):
            w.append(x=np.zeros(3, np.float32), action=[0.0], discount=5.0)
        with pytest.raises(ValueError, match="`x`.*not finite"):
            w.append(x=np.array([0, np.inf, 0], np.float32), action=[0.0])
        for t in range(5, 10):
            w.append(x=np.full(3, t, np.float32), action=[0.0], reward=1.0)
        w.append(x=np.zeros(3, np.float32))
        w.end_episode(terminal=True)
    seal = c.close_experiment("nan")["seal"]
    assert (seal["episodes"], seal["steps"]) == (1, 11), seal
    assert daemon_rejections(c) == {}


def daemon_rejections(c):
    exps = c.status()["experiments"]
    return {k: v for e in exps for k, v in e.get("rejected_chunks", {}).items() if v}


FORKED = """
import os, sys
import numpy as np
import raed
c = raed.connect(sys.argv[1])
w = c.writer("forked")
s = c.stream("forked", batch_size=4, n=1)
for t in range(5):
    w.append(x=np.full(3, t, np.float32), action=[0.0], reward=1.0)
w.flush()
pid = os.fork()
if pid == 0:
    # The child: the parent's handles refuse it, and its normal exit
    # (finalizers, garbage collection) touches none of them.
    for use in (lambda: w.append(x=np.zeros(3, np.float32), action=[0.0]),
                lambda: w.flush(), lambda: s.next(), lambda: c.status()):
        try:
            use()
            print("child: a parent's handle served the child", flush=True)
            sys.exit(3)
        except raed.RaedError as e:
            assert "fork" in str(e), e
    del w, s, c
    sys.exit(0)
_, st = os.waitpid(pid, 0)
assert os.waitstatus_to_exitcode(st) == 0, st
for t in range(5, 10):
    w.append(x=np.full(3, t, np.float32), action=[0.0], reward=1.0)
w.append(x=np.zeros(3, np.float32))
w.end_episode(terminal=True)
w.close()
s.next()
s.close()
print("parent: done", flush=True)
"""


def test_a_forked_child_cannot_act_for_the_parents_handles(daemon):
    c = daemon.client()
    c.create_experiment("forked", SCHEMA)
    r = subprocess.run([sys.executable, "-c", FORKED, str(daemon.root)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "parent: done" in r.stdout, r.stdout + r.stderr
    assert "HandleNotOwnedByInstance" not in r.stderr, r.stderr
    seal = c.close_experiment("forked")["seal"]
    # The parent's episode, whole: 11 steps, not cut by the child's exit.
    assert (seal["episodes"], seal["steps"]) == (1, 11), seal


def test_objects_of_one_thread_refuse_another_and_batches_travel(daemon):
    """A client, writer or stream used on a thread other than its own
    raises RaedError naming both threads (it was pyo3's PanicException, a
    BaseException with a Rust backtrace); batches go to any thread, and
    one let go there frees its loan for the stream (issue 36, item 12)."""
    c = daemon.client()
    c.create_experiment("t", SCHEMA)
    fill(c, "t")
    w = c.writer("t")
    s = c.stream("t", batch_size=8, n=1, prefetch=2)
    raised = []

    def other():
        for use in (lambda: c.status(), lambda: c.writer("t"), lambda: c.stream("t"), lambda: w.append(x=np.zeros(3, np.float32)),
                    lambda: s.next(), lambda: next(s), lambda: w.steps_sent):
            try:
                use()
                raised.append(None)
            except raed.RaedError as e:
                raised.append(str(e))

    t = threading.Thread(target=other, name="helper")
    t.start()
    t.join()
    assert len(raised) == 7 and all(r is not None and "belongs to thread 'MainThread'" in r and "'helper'" in r for r in raised), raised
    # Still usable on its own thread.
    w.append(x=np.zeros(3, np.float32))
    w.close()
    # A loader thread receives batches, the main thread reads and drops
    # them: far more than the borrow limit, so every loan came back.
    import queue

    q = queue.Queue(maxsize=4)

    def loader():
        own = c_loader = raed.connect(daemon.root)
        st = c_loader.stream("t", batch_size=8, n=1, prefetch=2)
        for _ in range(60):
            q.put(st.next())
        q.put(None)
        while not q.empty():
            time.sleep(0.01)
        st.next()  # takes back what the main thread let go
        st.close()
        del own

    lt = threading.Thread(target=loader, name="loader")
    lt.start()
    seen = 0
    while (b := q.get()) is not None:
        assert b.size == 8 and b.offline + b.online == 8 and b["reward"].shape == (8,)
        assert np.all(b["reward"] == 1.0)
        seen += 1
        del b
    lt.join(timeout=60)
    assert seen == 60 and not lt.is_alive()
    s.close()


def test_objects_let_go_on_another_thread_are_closed_on_their_own(daemon):
    """A writer with an episode open and a stream whose last references go
    on another thread are closed on their own thread at its next call into
    raed: the episode ends truncated and the stream's slot is freed. Before,
    pyo3 leaked them there (iceoryx2's ports cannot be dropped on another
    thread), and both stayed open until the process ended."""
    c = daemon.client()
    c.create_experiment("g", SCHEMA)
    fill(c, "g")

    def exp():
        return next(e for e in c.status()["experiments"] if e["name"] == "g")

    w = c.writer("g")
    for t in range(5):
        w.append(x=np.full(3, t, np.float32), action=[0.0], reward=1.0)
    w.sync()
    s = c.stream("g", batch_size=8, n=1, prefetch=1)
    s.next()
    before = exp()
    assert before["connected_actors"] == 1 and before["open_episodes"] == 1 and len(before["streams"]) == 1, before
    held = [w, s]
    del w, s
    t = threading.Thread(target=held.clear, name="dropper")
    t.start()
    t.join()
    assert not held
    # The main thread's next calls let them go, closing them.
    deadline = time.monotonic() + 30
    while True:
        e = exp()
        if e["connected_actors"] == 0 and e["open_episodes"] == 0 and not e["streams"]:
            break
        assert time.monotonic() < deadline, e
        time.sleep(0.05)
    assert e["episodes"] == 4, e
    # A thread that ends takes its objects' ends with it: a writer made on
    # a worker thread and let go on the main one closes when the worker ends.
    go = threading.Event()
    out = []

    def worker():
        own = raed.connect(daemon.root)
        wr = own.writer("g")
        wr.append(x=np.zeros(3, np.float32), action=[0.0], reward=1.0)
        wr.sync()
        out.extend([own, wr])
        go.wait()

    t = threading.Thread(target=worker, name="worker")
    t.start()
    while len(out) < 2:
        time.sleep(0.01)
    assert exp()["connected_actors"] == 1
    out.clear()  # let go on the main thread: kept for the worker
    go.set()
    t.join()
    deadline = time.monotonic() + 30
    while (e := exp())["connected_actors"] != 0 or e["open_episodes"] != 0:
        assert time.monotonic() < deadline, e
        time.sleep(0.05)


def test_held_batches_past_the_stream_limit_raise_naming_it(daemon):
    """A stream lends 2·(prefetch + 1)·held batches at once: past that,
    next() raises RaedError naming the limit and how to raise it (it said
    only "ExceedsMaxBorrows"); `held` raises it; a batch let go frees its
    loan (issue 36, item 12)."""
    c = daemon.client()
    c.create_experiment("b", SCHEMA)
    fill(c, "b")
    for held, lendable in [(None, 12), (4, 24)]:
        s = c.stream("b", batch_size=8, n=1, prefetch=2, held=held)
        kept = [s.next() for _ in range(lendable)]
        with pytest.raises(raed.RaedError, match=f"lends {lendable} at once .* held \\(at most 64\\)"):
            s.next()
        kept.pop(0)
        assert s.next().size == 8  # one let go: one more
        s.close()
    with pytest.raises(raed.RefusedError, match="held 65: must be in 1..=64"):
        c.stream("b", held=65)
