"""The peers' side of the peer benchmark (run by bench/peers/run.sh).

    python peers.py SYSTEM SHAPE --steps N --batches K --repeats R
    python peers.py SYSTEM open --steps N --repeats R --cap S --dir D

    python peers.py cpprb-per|torchrl-per SHAPE --steps N --batches K  (prioritized; run by `raed bench --ipc`)
    python peers.py reverb-remote serve|sample|insert ...              (across a link; run by `raed bench --remote`)

SYSTEM: torchrl | cpprb | sb3 | reverb.  SHAPE: state (obs f32[24]) or
vision (obs u8[84,84,3]); action f32[6], reward f32, discount/done.

Per repetition (fresh buffers):
  * an offline buffer pre-filled with N steps (not timed);
  * insert: 4 producer processes generate N/4 steps each in 1000-step
    episodes and send each episode (observations once, N+1 of them, plus
    actions and rewards) to the process that owns the buffers over a
    multiprocessing pipe; the owner adds it the library's normal way (N-step
    where the library does it at insert). Timed from starting the producers
    until every step is in the buffer. Reverb: 4 client processes write
    5-step trajectory items straight to the server (its own transport).
  * sample: K mixed batches of 256 (128 offline + 128 online), 5-step,
    gamma 0.99, as one batch of arrays: N-step return, discount, obs,
    bootstrap obs, action; in the owner process (how these libraries are
    used) except Reverb (a consumer client process).
  * memory: RSS of the owner (after sampling) + the producers' peaks, bytes
    on disk (TorchRL's memmap files), bytes in /dev/shm.
Every result is a JSON line on stdout.
"""

import argparse
import json
import multiprocessing as mp
import os
import shutil
import subprocess
import sys
import tempfile
import time

import numpy as np

EPISODE = 1000
B = 256
HALF = B // 2
N_STEP = 5
GAMMA = 0.99
PRODUCERS = 4


def obs_shape(shape):
    return (84, 84, 3) if shape == "vision" else (24,)


def obs_dtype(shape):
    return np.uint8 if shape == "vision" else np.float32


def step_bytes(shape):
    return int(np.prod(obs_shape(shape))) * np.dtype(obs_dtype(shape)).itemsize + 24 + 4 + 4


def rss(pid=None):
    import psutil

    return psutil.Process(pid).memory_info().rss


def peak_rss_self():
    """VmHWM of this process (ru_maxrss would carry the parent's peak across exec)."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024
    return 0


def shm_used():
    s = os.statvfs("/dev/shm")
    return (s.f_blocks - s.f_bfree) * s.f_frsize


def du(path):
    n = 0
    for dp, _, fs in os.walk(path):
        for f in fs:
            try:
                n += os.lstat(os.path.join(dp, f)).st_blocks * 512
            except OSError:
                pass
    return n


def episode(shape, rng, n):
    """One episode: n+1 observations (the last is the final one), n actions and rewards."""
    if shape == "vision":
        obs = rng.integers(0, 256, size=(n + 1, 84, 84, 3), dtype=np.uint8)
    else:
        obs = rng.random((n + 1, 24), dtype=np.float32)
    act = rng.random((n, 6), dtype=np.float32)
    rew = np.full((n,), 0.5, np.float32)
    return obs, act, rew


def producer(conn, go, shape, steps, seed):
    rng = np.random.default_rng(seed)
    base = episode(shape, rng, EPISODE)
    conn.send("ready")
    go.wait()
    left = steps
    while left > 0:
        n = min(EPISODE, left)
        obs, act, rew = base
        conn.send((obs[: n + 1], act[:n], rew[:n]))
        left -= n
    conn.send(None)
    conn.send(peak_rss_self())
    conn.close()


def run_producers(shape, steps, add_episode):
    """4 producer processes -> pipes -> add_episode(obs, act, rew) in this process."""
    per = steps // PRODUCERS
    ctx = mp.get_context("spawn")
    pipes, procs = [], []
    go = ctx.Event()
    for i in range(PRODUCERS):
        a, b = ctx.Pipe(duplex=False)
        p = ctx.Process(target=producer, args=(b, go, shape, per, 100 + i))
        p.start()
        b.close()
        pipes.append(a)
        procs.append(p)
    for c in pipes:
        assert c.recv() == "ready"
    # Timed from here: the producers have started and made their data.
    t = time.perf_counter()
    go.set()
    live = list(pipes)
    peaks = 0
    from multiprocessing.connection import wait

    while live:
        for c in wait(live):
            msg = c.recv()
            if msg is None:
                peaks += c.recv()
                live.remove(c)
            else:
                add_episode(*msg)
    secs = time.perf_counter() - t
    for p in procs:
        p.join()
    return per * PRODUCERS, secs, peaks


# ---------------------------------------------------------------- cpprb


class Cpprb:
    name = "cpprb"
    how = ("cpprb.ReplayBuffer(Nstep={size:5, gamma:0.99}) x2 (offline, online), obs and next_obs stored; "
           "N-step computed in add(); episodes from 4 producer processes over pipes, add() per episode + on_episode_end() "
           "(MPReplayBuffer has no Nstep); sample = rb_off.sample(128) + rb_on.sample(128), concatenated")

    def __init__(self, shape, cap):
        import cpprb

        self.shape = shape
        o = {"shape": obs_shape(shape), "dtype": obs_dtype(shape)}
        env = {"obs": o, "act": {"shape": 6, "dtype": np.float32}, "rew": {}, "next_obs": o, "done": {}}
        # next_of="obs" (obs stored once) drops next_obs from samples when Nstep is on (cpprb 11.0.0), so next_obs is stored.
        kw = dict(Nstep={"size": N_STEP, "gamma": GAMMA, "rew": "rew", "next": "next_obs"})
        self.off = cpprb.ReplayBuffer(cap, env, **kw)
        self.on = cpprb.ReplayBuffer(cap, env, **kw)

    def _add(self, rb, obs, act, rew):
        n = len(act)
        rb.add(obs=obs[:n], act=act, rew=rew, next_obs=obs[1:], done=np.zeros(n, np.float32))
        rb.on_episode_end()

    def prefill(self, obs, act, rew):
        # add() with Nstep rewrites its inputs in place: hand it copies.
        self._add(self.off, obs.copy(), act.copy(), rew.copy())

    def add_episode(self, obs, act, rew):
        self._add(self.on, obs, act, rew)

    def sample(self):
        a = self.off.sample(HALF)
        b = self.on.sample(HALF)
        return {k: np.concatenate([a[k], b[k]]) for k in a}

    def disk(self):
        return 0


# ---------------------------------------------------------------- SB3


class Sb3:
    name = "sb3"
    how = ("stable_baselines3 NStepReplayBuffer(n_steps=5, gamma=0.99) x2 (offline, online), n_envs=1, obs and next_obs "
           "stored (SB3's default layout); N-step computed in sample(); episodes from 4 producer processes over pipes, add() "
           "per step (SB3's API); sample = two sample(128) calls, torch.cat of the fields")

    def __init__(self, shape, cap):
        import gymnasium as gym
        from stable_baselines3.common.buffers import NStepReplayBuffer

        o = gym.spaces.Box(0, 255, obs_shape(shape), np.uint8) if shape == "vision" else gym.spaces.Box(-1, 1, (24,), np.float32)
        a = gym.spaces.Box(-1, 1, (6,), np.float32)
        self.off = NStepReplayBuffer(cap, o, a, device="cpu", n_steps=N_STEP, gamma=GAMMA)
        self.on = NStepReplayBuffer(cap, o, a, device="cpu", n_steps=N_STEP, gamma=GAMMA)
        self.infos = [{}]

    def _add(self, rb, obs, act, rew):
        n = len(act)
        done = np.zeros(1, np.float32)
        for i in range(n):
            last = i == n - 1
            rb.add(obs[i : i + 1], obs[i + 1 : i + 2], act[i : i + 1], rew[i : i + 1], np.ones(1, np.float32) if last else done,
                   [{"TimeLimit.truncated": True}] if last else self.infos)

    def prefill(self, obs, act, rew):
        # Fast path for the untimed pre-fill: the arrays SB3's add() writes.
        rb, n = self.off, len(act)
        p = rb.pos
        rb.observations[p : p + n, 0] = obs[:n]
        rb.next_observations[p : p + n, 0] = obs[1:]
        rb.actions[p : p + n, 0] = act
        rb.rewards[p : p + n, 0] = rew
        rb.dones[p : p + n, 0] = 0
        rb.dones[p + n - 1, 0] = 1
        rb.timeouts[p : p + n, 0] = 0
        rb.timeouts[p + n - 1, 0] = 1
        rb.pos = (p + n) % rb.buffer_size
        rb.full = rb.full or rb.pos == 0

    def add_episode(self, obs, act, rew):
        self._add(self.on, obs, act, rew)

    def sample(self):
        import torch

        a = self.off.sample(HALF)
        b = self.on.sample(HALF)
        return [torch.cat([x, y]) for x, y in zip(a, b)]

    def disk(self):
        return 0


# ---------------------------------------------------------------- TorchRL


class TorchRL:
    name = "torchrl"
    how = ("torchrl OfflineToOnlineReplayBuffer(offline ReplayBuffer(LazyMemmapStorage), online LazyMemmapStorage, "
           "offline_fraction=0.5, batch_size=256); N-step by torchrl.data.postprocs.MultiStep(0.99, 5) applied to each "
           "episode before extend() (as a collector's postproc; TED layout stores obs and next obs); episodes from 4 producer "
           "processes over pipes; sample = rb.sample(256) (exact 128/128 split, concatenated TensorDict)")

    def __init__(self, shape, cap, scratch):
        import torch
        from torchrl.data import LazyMemmapStorage, OfflineToOnlineReplayBuffer, ReplayBuffer
        from torchrl.data.postprocs import MultiStep

        torch.set_num_threads(1)
        self.scratch = scratch
        self.shape = shape
        off_store = LazyMemmapStorage(cap, scratch_dir=os.path.join(scratch, "off"))
        self.off = ReplayBuffer(storage=off_store)
        self.rb = OfflineToOnlineReplayBuffer(self.off, online_storage=LazyMemmapStorage(cap, scratch_dir=os.path.join(scratch, "on")),
                                              offline_fraction=0.5, batch_size=B)
        self.ms = MultiStep(gamma=GAMMA, n_steps=N_STEP)

    def _td(self, obs, act, rew):
        import torch
        from tensordict import TensorDict

        n = len(act)
        o = torch.from_numpy(obs)
        done = torch.zeros(n, 1, dtype=torch.bool)
        trunc = done.clone()
        trunc[-1] = True
        td = TensorDict({
            "observation": o[:n], "action": torch.from_numpy(act),
            "done": torch.zeros(n, 1, dtype=torch.bool), "terminated": torch.zeros(n, 1, dtype=torch.bool),
            "next": TensorDict({"observation": o[1:], "reward": torch.from_numpy(rew).unsqueeze(-1), "done": trunc,
                                "terminated": torch.zeros(n, 1, dtype=torch.bool), "truncated": trunc}, [n]),
        }, [n])
        return self.ms(td.unsqueeze(0)).squeeze(0)

    def prefill(self, obs, act, rew):
        # MultiStep rewrites its input in place: hand it copies.
        self.off.extend(self._td(obs.copy(), act.copy(), rew.copy()))

    def add_episode(self, obs, act, rew):
        self.rb.extend(self._td(obs, act, rew))

    def sample(self):
        return self.rb.sample(B)

    def disk(self):
        return du(self.scratch)


# ---------------------------------------------------------------- prioritized replay


class CpprbPer:
    name = "cpprb-per"
    how = ("cpprb.PrioritizedReplayBuffer(alpha=0.6, Nstep={size:5, gamma:0.99}) x2 (offline, online), obs and next_obs "
           "stored; batch = sample(128, beta=0.4) from each, concatenated; then update_priorities(indexes, p) on each "
           "(256 updates per batch)")

    def __init__(self, shape, cap):
        import cpprb

        o = {"shape": obs_shape(shape), "dtype": obs_dtype(shape)}
        env = {"obs": o, "act": {"shape": 6, "dtype": np.float32}, "rew": {}, "next_obs": o, "done": {}}
        kw = dict(alpha=0.6, Nstep={"size": N_STEP, "gamma": GAMMA, "rew": "rew", "next": "next_obs"})
        self.bufs = [cpprb.PrioritizedReplayBuffer(cap, env, **kw), cpprb.PrioritizedReplayBuffer(cap, env, **kw)]

    def prefill(self, k, obs, act, rew):
        n = len(act)
        rb = self.bufs[k]
        rb.add(obs=obs[:n].copy(), act=act.copy(), rew=rew.copy(), next_obs=obs[1:].copy(), done=np.zeros(n, np.float32))
        rb.on_episode_end()

    def sample(self):
        a = self.bufs[0].sample(HALF, beta=0.4)
        b = self.bufs[1].sample(HALF, beta=0.4)
        return a, b

    def update(self, batch, prios):
        a, b = batch
        self.bufs[0].update_priorities(a["indexes"], prios[:HALF])
        self.bufs[1].update_priorities(b["indexes"], prios[HALF:])


class TorchRLPer:
    name = "torchrl-per"
    how = ("torchrl TensorDictReplayBuffer(LazyTensorStorage, PrioritizedSampler(alpha=0.6, beta=0.4), batch_size=128) x2 "
           "(offline, online); N-step by MultiStep(0.99, 5) at insert; batch = sample() from each, torch.cat; then "
           "update_tensordict_priority on each with a `td_error` of 128 (256 updates per batch)")

    def __init__(self, shape, cap):
        import torch
        from torchrl.data import LazyTensorStorage, PrioritizedSampler, TensorDictReplayBuffer
        from torchrl.data.postprocs import MultiStep

        torch.set_num_threads(1)
        self.bufs = [TensorDictReplayBuffer(storage=LazyTensorStorage(cap), sampler=PrioritizedSampler(cap, alpha=0.6, beta=0.4),
                                            batch_size=HALF, priority_key="td_error") for _ in range(2)]
        self.helper = TorchRL.__new__(TorchRL)
        self.helper.ms = MultiStep(gamma=GAMMA, n_steps=N_STEP)

    def prefill(self, k, obs, act, rew):
        self.bufs[k].extend(TorchRL._td(self.helper, obs.copy(), act.copy(), rew.copy()))

    def sample(self):
        import torch

        a = self.bufs[0].sample()
        b = self.bufs[1].sample()
        return a, b, torch.cat([a, b])

    def update(self, batch, prios):
        import torch

        a, b, _ = batch
        p = torch.from_numpy(prios)
        a.set("td_error", p[:HALF])
        b.set("td_error", p[HALF:])
        self.bufs[0].update_tensordict_priority(a)
        self.bufs[1].update_tensordict_priority(b)


def per_rep(system, shape, steps, batches):
    """Prioritized 50/50 batches of 256 with 256 priority updates each, from two buffers of `steps` steps each
    (pre-filled, not timed): batches/s of sample + update, and updates/s of the updates alone."""
    buf = CpprbPer(shape, steps) if system == "cpprb-per" else TorchRLPer(shape, steps)
    rng = np.random.default_rng(1)
    obs, act, rew = episode(shape, rng, EPISODE)
    for k in range(2):
        left = steps
        while left > 0:
            n = min(EPISODE, left)
            buf.prefill(k, obs[: n + 1], act[:n], rew[:n])
            left -= n
    prios = [rng.random(B).astype(np.float32) + 0.01 for _ in range(16)]
    for i in range(5):
        buf.update(buf.sample(), prios[i % 16])
    t = time.perf_counter()
    upd = 0.0
    for i in range(batches):
        x = buf.sample()
        u = time.perf_counter()
        buf.update(x, prios[i % 16])
        upd += time.perf_counter() - u
    secs = time.perf_counter() - t
    return {"batches_per_s": batches / secs, "updates_per_s": batches * B / upd, "update_share": upd / secs}


# ---------------------------------------------------------------- Reverb


def reverb_producer(addr, shape, steps, seed, q, go, table):
    import reverb

    client = reverb.Client(addr)
    rng = np.random.default_rng(seed)
    obs, act, rew = episode(shape, rng, EPISODE)
    disc = np.ones((), np.float32)
    left = steps
    q.put("ready")
    go.wait()
    with client.trajectory_writer(num_keep_alive_refs=N_STEP + 1) as w:
        while left > 0:
            n = min(EPISODE, left)
            for i in range(n):
                w.append({"obs": obs[i], "action": act[i], "reward": rew[i], "discount": disc})
                if i >= N_STEP:
                    # item: obs at t, action, the 5 rewards and discounts, bootstrap obs at t+5
                    h = w.history
                    w.create_item(table, 1.0, {"obs": h["obs"][-N_STEP - 1], "action": h["action"][-N_STEP - 1],
                                               "reward": h["reward"][-N_STEP - 1 : -1], "discount": h["discount"][-N_STEP - 1 : -1],
                                               "next_obs": h["obs"][-1]})
                    # as Acme's adders do: keep at most 25 items in flight
                    w.flush(block_until_num_items=25)
            w.end_episode()
            left -= n
        w.flush()
    q.put(peak_rss_self())


class Reverb:
    name = "reverb"
    how = ("dm-reverb server (in the owner process) with two uniform tables (offline, online, max_size = N, "
           "MinSize(1) limiter); 4 client processes each with a TrajectoryWriter writing one 5-step item per step "
           "(obs_t, a_t, r_t..t+4, d_t..t+4, obs_t+5); N-step return computed from the sampled item (numpy) in the "
           "consumer; consumer = a separate client process sampling 128 from each table with "
           "reverb.TrajectoryDataset (tf.data, batched), concatenated")


def reverb_consumer(addr, shape, batches, q):
    import reverb
    import tensorflow as tf

    client = reverb.Client(addr)
    ds = {t: reverb.TrajectoryDataset.from_table_signature(server_address=addr, table=t, max_in_flight_samples_per_worker=2 * HALF)
          .batch(HALF, drop_remainder=True).prefetch(2) for t in ("offline", "online")}
    its = {t: iter(d) for t, d in ds.items()}
    g = (GAMMA ** np.arange(N_STEP)).astype(np.float32)

    def one():
        parts = [next(its[t]).data for t in ("offline", "online")]
        out = {k: np.concatenate([p[k].numpy() for p in parts]) for k in parts[0]}
        d = np.cumprod(np.concatenate([np.ones((B, 1), np.float32), out["discount"][:, :-1]], 1), 1)
        ret = (out["reward"] * d * g).sum(1)
        disc = GAMMA ** N_STEP * out["discount"].prod(1)
        return ret, disc, out

    for _ in range(5):
        one()
    t = time.perf_counter()
    for _ in range(batches):
        one()
    secs = time.perf_counter() - t
    del client
    q.put((secs, peak_rss_self()))


def reverb_shape_rep(shape, steps, batches):
    import reverb

    tables = reverb_tables(shape, steps)
    server = reverb.Server(tables=tables)
    addr = f"localhost:{server.port}"
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    # Offline pre-fill (not timed): 4 client processes into "offline" too.
    def fill(table, n):
        go = ctx.Event()
        ps = [ctx.Process(target=reverb_producer, args=(addr, shape, n // PRODUCERS, 200 + i + (0 if table == "online" else 50), q, go, table))
              for i in range(PRODUCERS)]
        for p in ps:
            p.start()
        for _ in ps:
            assert q.get() == "ready"
        t = time.perf_counter()  # timed from here: the clients are up
        go.set()
        peaks = sum(q.get() for _ in ps)
        for p in ps:
            p.join()
        return time.perf_counter() - t, peaks

    fill("offline", steps)
    secs, peaks = fill("online", steps)
    c = ctx.Process(target=reverb_consumer, args=(addr, shape, batches, q))
    c.start()
    sample_s, cpeak = q.get()
    c.join()
    info = reverb.Client(addr).server_info()
    owner = rss()
    server.stop()
    return {"insert_steps": (steps // PRODUCERS) * PRODUCERS, "insert_s": secs, "sample_s": sample_s,
            "rss_bytes": owner + peaks + cpeak, "rss_detail": {"server": owner, "producers_peak": peaks, "consumer_peak": cpeak},
            "items": {k: v.current_size for k, v in info.items()}}


# ------------------------------------------- Reverb across a link (raed bench --remote)


def reverb_tables(shape, steps):
    import reverb
    import tensorflow as tf

    dt = tf.uint8 if shape == "vision" else tf.float32
    sig = {"obs": tf.TensorSpec(obs_shape(shape), dt), "action": tf.TensorSpec((6,), tf.float32),
           "reward": tf.TensorSpec((N_STEP,), tf.float32), "discount": tf.TensorSpec((N_STEP,), tf.float32),
           "next_obs": tf.TensorSpec(obs_shape(shape), dt)}
    return [reverb.Table(name=t, sampler=reverb.selectors.Uniform(), remover=reverb.selectors.Fifo(), max_size=steps,
                         rate_limiter=reverb.rate_limiters.MinSize(1), signature=sig) for t in ("offline", "online")]


def reverb_insert(addr, shape, steps, table):
    """4 producer processes write `steps` in all into `table` at `addr`: their seconds, from go to the last flush."""
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    go = ctx.Event()
    ps = [ctx.Process(target=reverb_producer, args=(addr, shape, steps // PRODUCERS, 300 + i, q, go, table)) for i in range(PRODUCERS)]
    for p in ps:
        p.start()
    # Bounded waits: a producer that dies (a server it cannot write to)
    # fails the run rather than hanging it.
    for _ in ps:
        assert q.get(timeout=300) == "ready"
    t = time.perf_counter()
    go.set()
    for _ in ps:
        q.get(timeout=1800)
    secs = time.perf_counter() - t
    for p in ps:
        p.join()
    return secs


class Reply:
    """A queue's put for a function that reports through one."""

    def put(self, v):
        self.v = v


def reverb_remote(argv):
    """The Reverb side of `raed bench --remote`, one host's part per call:

        reverb-remote serve SHAPE STEPS PORT   the server, both tables filled with STEPS
                                               each by local producers; prints "ready",
                                               serves until stdin closes
        reverb-remote sample SHAPE BATCHES ADDR  a consumer on another host: BATCHES mixed batches
        reverb-remote insert SHAPE STEPS ADDR    4 producers on another host: STEPS into "online"
    """
    import reverb

    what, shape, n, where = argv[0], argv[1], int(argv[2]), argv[3]
    if what == "serve":
        server = reverb.Server(tables=reverb_tables(shape, n), port=int(where))
        for t in ("offline", "online"):
            reverb_insert(f"localhost:{where}", shape, n, t)
        print("ready", flush=True)
        sys.stdin.read()
        server.stop()
    elif what == "sample":
        r = Reply()
        reverb_consumer(where, shape, n, r)
        secs = r.v[0]
        print(json.dumps({"batches": n, "batches_per_s": n / secs, "seconds": secs}), flush=True)
    elif what == "insert":
        secs = reverb_insert(where, shape, n, "online")
        steps = (n // PRODUCERS) * PRODUCERS
        print(json.dumps({"steps": steps, "bytes": steps * step_bytes(shape), "seconds": secs}), flush=True)
    else:
        raise SystemExit(f"reverb-remote: unknown part {what}")


# ---------------------------------------------------------------- driver


def make(system, shape, cap, scratch):
    if system == "cpprb":
        return Cpprb(shape, cap)
    if system == "sb3":
        return Sb3(shape, cap)
    if system == "torchrl":
        return TorchRL(shape, cap, scratch)
    raise SystemExit(f"unknown system {system}")


def shape_rep(system, shape, steps, batches, scratch_root):
    if system == "reverb":
        return reverb_shape_rep(shape, steps, batches)
    scratch = tempfile.mkdtemp(prefix=f"{system}-{shape}-", dir=scratch_root)
    try:
        shm0 = shm_used()
        buf = make(system, shape, steps, scratch)
        rng = np.random.default_rng(1)
        obs, act, rew = episode(shape, rng, EPISODE)
        left = steps
        while left > 0:
            n = min(EPISODE, left)
            buf.prefill(obs[: n + 1], act[:n], rew[:n])
            left -= n
        n_ins, secs, peaks = run_producers(shape, steps, buf.add_episode)
        for _ in range(5):
            buf.sample()
        t = time.perf_counter()
        for _ in range(batches):
            x = buf.sample()
        sample_s = time.perf_counter() - t
        owner = rss()
        out = {"insert_steps": n_ins, "insert_s": secs, "sample_s": sample_s, "rss_bytes": owner + peaks,
               "rss_detail": {"owner": owner, "producers_peak": peaks}, "disk_bytes": buf.disk(), "shm_bytes": max(0, shm_used() - shm0)}
        del buf, x
        return out
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


# ---- open time of a 1e7-step state dataset


def open_prepare(system, steps, d):
    """Fills a state buffer of `steps` steps and saves it the library's way (not timed)."""
    rng = np.random.default_rng(2)
    obs, act, rew = episode("state", rng, EPISODE)
    if system == "torchrl":
        buf = TorchRL("state", steps, os.path.join(d, "scratch"))
        td = buf._td(obs, act, rew)
        from tensordict import TensorDict  # noqa: F401
        import torch

        k = steps // EPISODE
        big = torch.cat([td] * min(k, 100))
        while len(buf.off) < steps:
            buf.off.extend(big[: min(len(big), steps - len(buf.off))])
        buf.off.dumps(os.path.join(d, "saved"))
    elif system == "cpprb":
        buf = Cpprb("state", steps)
        for _ in range(steps // EPISODE):
            buf.prefill(obs, act, rew)
        buf.off.save_transitions(os.path.join(d, "saved.npz"), safe=True)
    elif system == "sb3":
        from stable_baselines3.common.save_util import save_to_pkl

        buf = Sb3("state", steps)
        for _ in range(steps // EPISODE):
            buf.prefill(obs, act, rew)
        save_to_pkl(os.path.join(d, "saved.pkl"), buf.off)
    return du(d)


def open_load(system, steps, d):
    """In a fresh process: open the saved dataset and sample the first 5-step batch."""
    t = time.perf_counter()
    if system == "torchrl":
        import torch
        from torchrl.data import LazyMemmapStorage, ReplayBuffer

        rb = ReplayBuffer(storage=LazyMemmapStorage(steps, scratch_dir=tempfile.mkdtemp(prefix="load-", dir=d)))
        rb.loads(os.path.join(d, "saved"))
        x = rb.sample(B)
    elif system == "cpprb":
        # A buffer configured as the saved one (cpprb refuses Nstep data in a plain buffer).
        rb = Cpprb("state", steps).off
        rb.load_transitions(os.path.join(d, "saved.npz"))
        x = rb.sample(B)
    elif system == "sb3":
        from stable_baselines3.common.save_util import load_from_pkl

        rb = load_from_pkl(os.path.join(d, "saved.pkl"))
        x = rb.sample(B)
    secs = time.perf_counter() - t
    print(json.dumps({"seconds": secs, "rss": rss(), "size": steps}))


def main():
    if sys.argv[1:2] == ["reverb-remote"]:
        return reverb_remote(sys.argv[2:])
    ap = argparse.ArgumentParser()
    ap.add_argument("system")
    ap.add_argument("shape")
    ap.add_argument("--steps", type=int, default=1_000_000)
    ap.add_argument("--batches", type=int, default=2000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--first-rep", type=int, default=0, help="the repetition number of the first result (run.sh alternates systems)")
    ap.add_argument("--cap", type=float, default=180.0)
    ap.add_argument("--dir", default="/var/tmp/peers-scratch")
    ap.add_argument("--load", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args()
    os.makedirs(a.dir, exist_ok=True)
    if a.load:
        return open_load(a.system, a.steps, a.dir)
    if a.system in ("cpprb-per", "torchrl-per"):
        how = CpprbPer.how if a.system == "cpprb-per" else TorchRLPer.how
        for rep in range(a.first_rep, a.first_rep + a.repeats):
            r = per_rep(a.system, a.shape, a.steps, a.batches)
            r.update({"workload": f"per_{a.shape}", "system": a.system.removesuffix("-per"), "shape": a.shape, "rep": rep,
                      "steps_per_side": a.steps, "batches": a.batches, "how": how})
            print(json.dumps(r), flush=True)
        return
    how = {"cpprb": Cpprb.how, "sb3": Sb3.how, "torchrl": TorchRL.how, "reverb": Reverb.how}[a.system]
    if a.shape == "open":
        d = tempfile.mkdtemp(prefix=f"open-{a.system}-", dir=a.dir)
        try:
            t = time.perf_counter()
            disk = open_prepare(a.system, a.steps, d)
            prep = time.perf_counter() - t
            for rep in range(a.first_rep, a.first_rep + a.repeats):
                try:
                    r = subprocess.run([sys.executable, __file__, a.system, "open", "--load", "--steps", str(a.steps), "--dir", d],
                                       capture_output=True, text=True, timeout=a.cap)
                    if r.returncode != 0:
                        print(json.dumps({"system": a.system, "shape": "open", "rep": rep, "error": r.stderr[-2000:]}), flush=True)
                        continue
                    v = json.loads(r.stdout.strip().splitlines()[-1])
                    print(json.dumps({"system": a.system, "shape": "open", "rep": rep, "steps": a.steps, "open_first_batch_s": v["seconds"],
                                      "rss_bytes": v["rss"], "disk_bytes": disk, "prepare_s": prep}), flush=True)
                except subprocess.TimeoutExpired:
                    print(json.dumps({"system": a.system, "shape": "open", "rep": rep, "steps": a.steps, "capped_s": a.cap, "disk_bytes": disk}), flush=True)
        finally:
            shutil.rmtree(d, ignore_errors=True)
        return
    sb = step_bytes(a.shape)
    for rep in range(a.first_rep, a.first_rep + a.repeats):
        r = shape_rep(a.system, a.shape, a.steps, a.batches, a.dir)
        r.update({"system": a.system, "shape": a.shape, "rep": rep, "batches": a.batches,
                  "insert_steps_per_s": r["insert_steps"] / r["insert_s"], "insert_gbps": r["insert_steps"] * sb / r["insert_s"] / 1e9,
                  "batches_per_s": a.batches / r["sample_s"], "how": how})
        print(json.dumps(r), flush=True)


if __name__ == "__main__":
    main()
