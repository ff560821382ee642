"""The Gymnasium and dm_env wrappers: every step reaches the archive, byte
for byte, while a learner samples."""

import threading

import numpy as np
import pytest

import raed

gymnasium = pytest.importorskip("gymnasium")


def sample_while(daemon, experiment, stop, got):
    c = raed.connect(daemon.root)
    while True:
        try:
            s = c.stream(experiment, batch_size=32, n=3, timeout=30)
            break
        except raed.NoBatchError:
            continue
    for b in s:
        got.append((b.online, b["obs/observation"].shape))
        if stop.is_set():
            break


def test_gymnasium_pendulum_lands_in_the_archive_byte_for_byte(daemon):
    import raed.gym

    c = daemon.client()
    env = raed.gym.Publish(gymnasium.make("Pendulum-v1"), c, "pend", create=True, min_size=64)
    assert raed.gym.schema_of(env) == {"observation": ("f32", (3,)), "action": ("f32", (1,))}
    want = []  # per episode: observations (final included), actions, rewards
    stop, got = threading.Event(), []
    learner = None
    rng = np.random.default_rng(0)
    for e in range(4):
        obs, _ = env.reset(seed=e)
        ep = {"obs": [obs], "action": [], "reward": []}
        done = False
        while not done:
            a = rng.uniform(-2, 2, size=(1,)).astype(np.float32)
            obs, r, term, trunc, _ = env.step(a)
            ep["obs"].append(obs)
            ep["action"].append(a)
            ep["reward"].append(np.float32(r))
            done = term or trunc
        want.append(ep)
        if learner is None:
            learner = threading.Thread(target=sample_while, args=(daemon, "pend", stop, got))
            learner.start()
    # A reset mid-episode ends it truncated at the current observation.
    obs, _ = env.reset(seed=99)
    a = np.zeros(1, np.float32)
    obs2, r, _, _, _ = env.step(a)
    want.append({"obs": [obs, obs2], "action": [a], "reward": [np.float32(r)]})
    env.close()
    stop.set()
    learner.join(60)
    assert got and all(shape == (32, 3) for _, shape in got)
    c.close_experiment("pend")

    a = c.archive("pend")
    eps = a.episodes()
    assert [e["length"] for e in eps] == [len(w["obs"]) for w in want]
    assert not any(e["terminal"] for e in eps), "Pendulum only truncates"
    obs_col, act_col, rew_col, disc_col = (a.column(k) for k in ("observation", "action", "reward", "discount"))
    for e, w in zip(eps, want):
        f, n = e["first_step"], e["length"]
        assert obs_col[f : f + n].tobytes() == np.stack(w["obs"]).astype(np.float32).tobytes()
        pad = np.zeros((1, 1), np.float32)
        assert act_col[f : f + n].tobytes() == np.concatenate([np.stack(w["action"]), pad]).tobytes()
        assert rew_col[f : f + n].tobytes() == np.array(w["reward"] + [0.0], np.float32).tobytes()
        assert (disc_col[f : f + n] == 1.0).all()
        assert e["episode_return"] == pytest.approx(float(np.sum(np.array(w["reward"], np.float32), dtype=np.float64)), rel=1e-6)


def test_gymnasium_dict_and_discrete_spaces():
    import raed.gym

    spaces = gymnasium.spaces

    class Toy(gymnasium.Env):
        observation_space = spaces.Dict({"pos": spaces.Box(-1, 1, (2,), np.float32), "cell": spaces.Discrete(5), "img": spaces.Box(0, 255, (4, 4, 3), np.uint8)})
        action_space = spaces.Discrete(3)

    assert raed.gym.schema_of(Toy()) == {"pos": ("f32", (2,)), "cell": ("i64", ()), "img": ("u8", (4, 4, 3)), "action": ("i64", ())}
    with pytest.raises(TypeError, match="Text"):
        raed.gym._fields(spaces.Text(5), "observation")


class Walk:
    """A small dm_env environment: a terminal episode and a truncated one."""

    def __init__(self, dm_env, limit):
        self.dm_env, self.limit, self.t = dm_env, limit, 0

    def reset(self):
        self.t = 0
        return self.dm_env.restart({"pos": np.zeros(2, np.float32), "img": np.zeros((2, 2, 3), np.uint8)})

    def step(self, action):
        self.t += 1
        obs = {"pos": np.full(2, self.t, np.float32), "img": np.full((2, 2, 3), self.t, np.uint8)}
        r = np.float32(self.t * float(action[0]))
        if self.t == 5:
            return self.dm_env.termination(r, obs)
        if self.t == self.limit:
            return self.dm_env.truncation(r, obs)
        return self.dm_env.transition(r, obs)

    def observation_spec(self):
        s = self.dm_env.specs
        return {"pos": s.Array((2,), np.float32, "pos"), "img": s.Array((2, 2, 3), np.uint8, "img")}

    def action_spec(self):
        return self.dm_env.specs.BoundedArray((1,), np.float32, -1, 1)

    def reward_spec(self):
        return self.dm_env.specs.Array((), np.float32)

    def discount_spec(self):
        return self.dm_env.specs.BoundedArray((), np.float32, 0, 1)

    def close(self):
        pass


def test_dm_env_episodes_end_terminal_or_truncated(daemon):
    dm_env = pytest.importorskip("dm_env")
    import raed.dm_env

    c = daemon.client()
    for limit, terminal in ((10, True), (3, False)):
        name = f"walk{limit}"
        env = raed.dm_env.Publish(Walk(dm_env, limit), c, name, create=True)
        ts = env.reset()
        while not ts.last():
            ts = env.step(np.array([0.5], np.float32))
        env.close()
        c.close_experiment(name)
        a = c.archive(name)
        (e,) = a.episodes()
        n = min(limit, 5) + 1
        assert (e["length"], e["terminal"]) == (n, terminal)
        np.testing.assert_array_equal(a.column("pos")[:, 0], np.arange(n, dtype=np.float32))
        np.testing.assert_array_equal(a.column("reward"), np.array([0.5 * t for t in range(1, n)] + [0], np.float32))
        want_disc = [1.0] * (n - 1) + [1.0]
        if terminal:
            want_disc[n - 2] = 0.0
        np.testing.assert_array_equal(a.column("discount"), np.array(want_disc, np.float32))
