"""`raed import` / `raed export` on datasets written by the formats' own
libraries: h5py writing the D4RL layout, Minari's DataCollector on
Gymnasium environments. Every step's values, flags and episode boundaries
equal the source's; the archive verifies and serves as offline data;
export to Minari reads back through Minari's own loader; bad input is an
error naming the file and the record and leaves no archive."""

import json
import os
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import h5py
import numpy as np
import pytest

import raed
from raed.datasets import ImportError_, export_dataset, import_dataset

from conftest import Daemon, binary


def raed_cli(root, *args):
    # `raed import`/`export` run their module with $RAED_PYTHON: this one.
    env = dict(os.environ, RAED_PYTHON=sys.executable)
    return subprocess.run([binary("raed"), "--root", str(root), *args], capture_output=True, text=True, env=env)


def nothing_left(root: Path) -> None:
    archives = root / "archives"
    assert not archives.exists() or not any(archives.iterdir()), list(archives.iterdir())
    assert not [p for p in root.iterdir() if p.name.startswith(".import-")] if root.exists() else True


def d4rl_file(path: Path, n=300, next_obs=False, seed=0):
    rng = np.random.default_rng(seed)
    terminals = np.zeros(n, bool)
    timeouts = np.zeros(n, bool)
    terminals[[40, 190]] = True
    timeouts[[120]] = True
    with h5py.File(path, "w") as f:
        f["observations"] = rng.standard_normal((n, 5)).astype(np.float32)
        f["actions"] = rng.uniform(-1, 1, (n, 2)).astype(np.float32)
        f["rewards"] = rng.uniform(0, 1, n)
        f["terminals"] = terminals
        f["timeouts"] = timeouts
        f["infos/qpos"] = rng.standard_normal((n, 3))
        if next_obs:
            f["next_observations"] = rng.standard_normal((n, 5)).astype(np.float32)
        f.attrs["env_name"] = "synthetic-medium-v2"
    return path


def episode_steps(a: raed.Archive):
    cols = {k: a.column(k) for k in list(a.schema.observations) + ["action", "reward", "discount", "flags"]}
    for e in a.episodes():
        s, n = e["first_step"], e["length"]
        yield e, {k: np.asarray(v[s : s + n]) for k, v in cols.items()}


@pytest.mark.parametrize("next_obs", [False, True])
def test_d4rl_steps_flags_and_boundaries_equal_the_file(root, tmp_path, next_obs):
    path = d4rl_file(tmp_path / "d.hdf5", next_obs=next_obs)
    aid = import_dataset("d4rl", path, root=root, name="d4rl", fields="observation=observations,qpos=infos/qpos", progress=False)
    a = raed.Archive.find(root, aid)
    assert a.sealed and a.meta["source"]["format"] == "d4rl" and a.meta["source"]["dataset"] == "synthetic-medium-v2"
    assert a.meta["source"]["fields"] == {"observation": "observations", "qpos": "infos/qpos"}
    with h5py.File(path) as f:
        obs, act, rew, nxt = f["observations"][:], f["actions"][:], f["rewards"][:], (f["next_observations"][:] if next_obs else None)
        qpos = f["infos/qpos"][:]
    # Episodes: rows 0..40 (terminal), 41..120 (timeout), 121..190
    # (terminal), 191..299 (the file's end: truncated).
    bounds = [(0, 41, True), (41, 121, False), (121, 191, True), (191, 300, False)]
    eps = list(episode_steps(a))
    assert len(eps) == 4
    for (i, j, terminal), (e, c) in zip(bounds, eps):
        t = j - i if (terminal or next_obs) else j - i - 1  # a timeout's last transition has no next observation
        assert e["terminal"] == terminal and e["length"] == t + 1
        np.testing.assert_array_equal(c["observation"][:t], obs[i : i + t])
        np.testing.assert_array_equal(c["qpos"][:t], qpos[i : i + t])
        if next_obs:
            np.testing.assert_array_equal(c["observation"][t], nxt[j - 1])
        np.testing.assert_array_equal(c["action"][:t], act[i : i + t])
        np.testing.assert_array_equal(c["reward"][:t], rew[i : i + t].astype(np.float32))
        want_flags = np.zeros(t + 1, np.uint8)
        want_flags[0] |= 1
        want_flags[-1] |= 2 | (4 if terminal else 0)
        np.testing.assert_array_equal(c["flags"], want_flags)
        want_discount = np.ones(t + 1, np.float32)
        if terminal:
            want_discount[t - 1] = 0
        np.testing.assert_array_equal(c["discount"], want_discount)
    r = raed_cli(root, "archives", "verify", aid)
    assert r.returncode == 0, r.stdout + r.stderr
    r = raed_cli(root, "archives", "inspect", aid)
    assert f"imported   d4rl {path.resolve()} (dataset synthetic-medium-v2; episodes all)" in r.stdout, r.stdout


@pytest.mark.parametrize("next_obs", [False, True])
def test_an_episode_larger_than_the_budget_is_imported_in_parts_as_if_whole(root, tmp_path, monkeypatch, next_obs):
    """An episode larger than the import's memory budget is read and
    archived in parts of what fits (it was refused): the archive holds the
    same episodes, steps, flags and returns as a whole import's."""
    path = d4rl_file(tmp_path / "d.hdf5", next_obs=next_obs)
    fields = "observation=observations,qpos=infos/qpos"
    whole = raed.Archive.find(root, import_dataset("d4rl", path, root=root, name="whole", fields=fields, progress=False))
    # The bytes of a row read: observations 5 f32, qpos 3 f64, actions 2
    # f32, rewards f64 (and next_observations 5 f32): parts of 13 steps,
    # so that every episode (42 to 110 steps) is split, and none evenly.
    row = 20 + 24 + 8 + 8 + (20 if next_obs else 0)
    monkeypatch.setenv("RAED_IMPORT_BUDGET", str(2 * 13 * row))
    import raed.datasets as ds

    split, add_parts = [], ds._Sink.add_parts
    monkeypatch.setattr(ds._Sink, "add_parts", lambda sink, p, w: (split.append(p.per), add_parts(sink, p, w))[1])
    parts = raed.Archive.find(root, import_dataset("d4rl", path, root=root, name="parts", fields=fields, progress=False))
    a, b = list(episode_steps(whole)), list(episode_steps(parts))
    assert len(a) == len(b) == 4 and split == [13] * 4, split
    for (ea, ca), (eb, cb) in zip(a, b):
        assert ea["length"] > 13 and ea["length"] % 13 != 0
        for k in ("first_step", "length", "terminal", "episode_return"):
            assert ea[k] == eb[k], (k, ea, eb)
        for k in ca:
            np.testing.assert_array_equal(ca[k], cb[k], err_msg=k)
    r = raed_cli(root, "archives", "verify", parts.id)
    assert r.returncode == 0, r.stdout + r.stderr
    # A budget smaller than one step refuses the file, naming it.
    monkeypatch.setenv("RAED_IMPORT_BUDGET", str(row))
    with pytest.raises(ImportError_) as e:
        import_dataset("d4rl", path, root=root, name="none", fields=fields, progress=False)
    assert "episode 0 (rows 0..40): one step takes" in str(e.value), str(e.value)


def test_an_imported_archive_serves_as_offline_data(root, tmp_path):
    aid = import_dataset("d4rl", d4rl_file(tmp_path / "d.hdf5"), root=root, name="imported", progress=False)
    d = Daemon(root)
    try:
        c = d.client()
        c.create_experiment("replay", "observation:f32[5];action:f32[2]", offline="names:imported", schedule={"schedule": "offline_only"})
        s = c.stream("replay", batch_size=32, n=1)
        assert s.archives == [aid]
        a = raed.Archive.find(root, aid)
        obs = a.column("observation")
        for _ in range(5):
            b = s.next()
            assert b.offline == 32
            np.testing.assert_array_equal(b["obs/observation"], obs[b["key"]])
        s.close()
    finally:
        d.stop()


def minari_dataset(base: Path, env_id: str, episodes: int, seed: int, **make):
    from minari import DataCollector

    os.environ["MINARI_DATASETS_PATH"] = str(base)
    env = DataCollector(gym.make(env_id, **make))
    for ep in range(episodes):
        env.reset(seed=seed + ep)
        while True:
            _, _, term, trunc, _ = env.step(env.action_space.sample())
            if term or trunc:
                break
    name = env_id.split("-")[0].lower()
    env.create_dataset(f"test/{name}-v0", algorithm_name="random", description="raed's test")
    return base / "test" / f"{name}-v0"


@pytest.mark.filterwarnings("ignore::UserWarning")
@pytest.mark.parametrize("env_id,make", [("Pendulum-v1", {"max_episode_steps": 30}), ("CartPole-v1", {})])
def test_minari_steps_flags_and_boundaries_equal_the_dataset_and_export_reads_back(root, tmp_path, env_id, make):
    import minari

    path = minari_dataset(tmp_path / "minari", env_id, 6, seed=3, **make)
    aid = import_dataset("minari", path, root=root, name="m", progress=False)
    a = raed.Archive.find(root, aid)
    assert a.meta["source"]["dataset"] == f"test/{env_id.split('-')[0].lower()}-v0"
    src = minari.MinariDataset(path / "data")
    eps = list(episode_steps(a))
    assert len(eps) == src.total_episodes == 6
    for ep, (e, c) in zip(src.iterate_episodes(), eps):
        t = len(ep.rewards)
        assert e["length"] == t + 1 and e["terminal"] == bool(ep.terminations[-1])
        np.testing.assert_array_equal(c["observation"], ep.observations)
        np.testing.assert_array_equal(c["action"][:t], ep.actions)
        np.testing.assert_array_equal(c["reward"][:t], ep.rewards.astype(np.float32))
    assert raed_cli(root, "archives", "verify", aid).returncode == 0

    # Export, then Minari's own loader.
    out = tmp_path / "exported"
    export_dataset("minari", aid, out, root=root, dataset_id="raed/exported-v0", progress=False)
    os.environ["MINARI_DATASETS_PATH"] = str(out)
    back = minari.load_dataset("raed/exported-v0")
    assert back.total_episodes == 6
    for ep, mine in zip(back.iterate_episodes(), src.iterate_episodes()):
        np.testing.assert_array_equal(ep.observations, mine.observations)
        np.testing.assert_array_equal(ep.actions, mine.actions)
        np.testing.assert_array_equal(ep.rewards, mine.rewards.astype(np.float32))
        np.testing.assert_array_equal(ep.terminations, mine.terminations)
        np.testing.assert_array_equal(ep.truncations[-1], not mine.terminations[-1])


def test_the_cli_imports_a_subset_and_refuses_bad_input(root, tmp_path):
    path = d4rl_file(tmp_path / "d.hdf5")
    r = raed_cli(root, "import", "d4rl", str(path), "--name", "sub", "--episodes", "1:3", "--tags", "a,b", "-q")
    assert r.returncode == 0, r.stderr
    aid = r.stdout.strip()
    a = raed.Archive.find(root, aid)
    assert len(a.episodes()) == 2 and a.meta["source"]["episodes"] == "1..3" and {"a", "b"} <= set(a.meta["experiment"]["tags"])
    r = raed_cli(root, "import", "hdf5", str(path))
    assert r.returncode == 2 and "invalid choice" in r.stderr
    r = raed_cli(root, "import", "minari", str(path))
    assert r.returncode == 2 and "not a Minari dataset" in r.stderr and str(path) in r.stderr


def bad(path: Path, edit) -> Path:
    d4rl_file(path)
    with h5py.File(path, "a") as f:
        edit(f)
    return path


CASES = [
    ("missing key", lambda f: f.__delitem__("actions"), "no 'actions' dataset"),
    ("mismatched lengths", lambda f: (f.__delitem__("actions"), f.create_dataset("actions", data=np.zeros((299, 2), np.float32))), "'actions' has 299 rows, 'rewards' has 300"),
    ("NaN reward", lambda f: f["rewards"].__setitem__(150, np.nan), "episode 2 (rows 121..190): reward at step 29 is nan"),
    ("no steps", lambda f: f["timeouts"].__setitem__(41, True), "episode 1 (rows 41..41): an episode with no steps"),
    ("unknown dtype", lambda f: (f.__delitem__("observations"), f.create_dataset("observations", data=np.zeros((300, 5), np.complex64))), "dtype complex64 has no raed column type"),
    # The daemon refuses such steps from actors: an import too (issue 36,
    # item 13: they were imported).
    ("NaN observation", lambda f: f["observations"].__setitem__((60, 2), np.nan), "episode 1 (rows 41..120): step 19: `observation` holds a value that is not finite"),
    ("infinite action", lambda f: f["actions"].__setitem__((10, 1), np.inf), "episode 0 (rows 0..40): step 10: `action` holds a value that is not finite"),
    # A file claiming steps of 16 GiB each (sparse: a few kB on disk) is
    # refused before any of it is read (it tried to allocate it); an
    # episode too large but of smaller steps is imported in parts.
    ("huge step", lambda f: (f.__delitem__("observations"), f.create_dataset("observations", shape=(300, 2**32), dtype=np.float32, chunks=(1, 2**16))), "episode 0 (rows 0..40): one step takes 16.0 GiB, and raed imports at most"),
]


@pytest.mark.parametrize("case,edit,says", CASES, ids=[c[0] for c in CASES])
def test_bad_d4rl_input_names_the_file_and_record_and_leaves_no_archive(root, tmp_path, case, edit, says):
    path = bad(tmp_path / "bad.hdf5", edit)
    with pytest.raises(ImportError_) as e:
        import_dataset("d4rl", path, root=root, progress=False)
    assert str(path) in str(e.value) and says in str(e.value), str(e.value)
    nothing_left(root)


def test_an_empty_file_is_refused_and_the_root_may_follow_the_command(root, tmp_path):
    path = tmp_path / "empty.hdf5"
    path.write_bytes(b"")
    r = raed_cli(root, "import", "d4rl", str(path))
    assert r.returncode == 2 and f"{path}: not a readable HDF5 file" in r.stderr and "Traceback" not in r.stderr, r.stderr
    nothing_left(root)
    # `--root` after the command, as the other commands take it (it was
    # "unrecognized arguments"); it wins over the one before.
    other = tmp_path / "other"
    r = raed_cli(root, "import", "d4rl", str(d4rl_file(tmp_path / "d.hdf5")), "-q", "--root", str(other))
    assert r.returncode == 0, r.stderr
    assert raed.Archive.find(other, r.stdout.strip()).meta["source"]["format"] == "d4rl"
    nothing_left(root)


def test_a_truncated_file_is_refused_and_leaves_no_archive(root, tmp_path):
    path = d4rl_file(tmp_path / "t.hdf5")
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 3])
    r = raed_cli(root, "import", "d4rl", str(path))
    assert r.returncode == 2 and str(path) in r.stderr, r.stderr
    nothing_left(root)


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_a_minari_episode_that_terminates_early_is_refused(root, tmp_path):
    path = minari_dataset(tmp_path / "minari", "Pendulum-v1", 2, seed=0, max_episode_steps=10)
    with h5py.File(path / "data" / "main_data.hdf5", "a") as f:
        t = f["episode_1/terminations"]
        v = t[:]
        v[3] = True
        t[...] = v
    with pytest.raises(ImportError_) as e:
        import_dataset("minari", path, root=root, progress=False)
    assert "episode 1: terminated at step 3, before its last step" in str(e.value)
    nothing_left(root)


# -- RLDS: datasets written by TFDS's own SequentialWriter ---------------


def tfds_or_skip():
    from raed.datasets import _tfds

    try:
        return _tfds()
    except ImportError_ as e:
        pytest.skip(str(e))


def rlds_dataset(out: Path, episodes=7, shard=3, empty_at=None, seed=0):
    """An RLDS dataset as envlogger's TFDS backend writes one: dict
    observations, terminal and truncated episodes, a one-step episode."""
    tfds = tfds_or_skip()
    from tensorflow_datasets.rlds import rlds_base

    cfg = rlds_base.DatasetConfig(
        name="toy",
        observation_info={"pos": tfds.features.Tensor(shape=(3,), dtype=np.float32), "pixels": tfds.features.Tensor(shape=(4, 4, 3), dtype=np.uint8)},
        action_info=tfds.features.Tensor(shape=(2,), dtype=np.float32),
        reward_info=np.float32,
        discount_info=np.float32,
    )
    d = out / "toy" / "1.0.0"
    d.mkdir(parents=True)
    ident = tfds.core.dataset_info.DatasetIdentity(name="toy", version=tfds.core.Version("1.0.0"), data_dir=str(d), module_name="")
    w = tfds.core.SequentialWriter(ds_info=rlds_base.build_info(cfg, ident), max_examples_per_shard=shard)
    w.initialize_splits(["train"])
    rng = np.random.default_rng(seed)
    eps = []
    for e in range(episodes):
        n = 0 if e == empty_at else (1 if e == 2 else 5 + e)
        steps = []
        for t in range(n):
            last = t == n - 1
            steps.append(
                {
                    "observation": {"pos": rng.standard_normal(3).astype(np.float32), "pixels": rng.integers(0, 255, (4, 4, 3), dtype=np.uint8)},
                    "action": rng.uniform(-1, 1, 2).astype(np.float32),
                    "reward": np.float32(rng.random()),
                    "discount": np.float32(0.0 if last and e % 2 == 0 else 1.0),
                    "is_first": t == 0,
                    "is_last": last,
                    "is_terminal": last and e % 2 == 0,
                }
            )
        eps.append({"steps": steps})
    w.add_examples({"train": eps})
    w.close_all()
    return d


def rlds_steps(tfds, d: Path):
    b = tfds.builder_from_directory(str(d))
    return [list(ep["steps"]) for ep in tfds.as_numpy(b.as_dataset(split="train", shuffle_files=False))]


def test_rlds_steps_flags_and_boundaries_equal_the_dataset_and_export_reads_back(root, tmp_path):
    tfds = tfds_or_skip()
    d = rlds_dataset(tmp_path / "rlds")
    aid = import_dataset("rlds", d.parent, root=root, name="toy", progress=False)
    a = raed.Archive.find(root, aid)
    assert a.meta["source"]["dataset"] == "toy/train" and a.meta["source"]["version"] == "1.0.0"
    src = rlds_steps(tfds, d)
    eps = list(episode_steps(a))
    assert len(eps) == len(src) == 7
    for steps, (e, c) in zip(src, eps):
        assert e["length"] == len(steps) and e["terminal"] == bool(steps[-1]["is_terminal"])
        for i, s in enumerate(steps):
            np.testing.assert_array_equal(c["pos"][i], s["observation"]["pos"])
            np.testing.assert_array_equal(c["pixels"][i], s["observation"]["pixels"])
            for k in ("action", "reward", "discount"):
                np.testing.assert_array_equal(c[k][i], s[k])
            assert c["flags"][i] == (1 if s["is_first"] else 0) | (2 if s["is_last"] else 0) | (4 if s["is_terminal"] else 0)
    assert raed_cli(root, "archives", "verify", aid).returncode == 0

    out = export_dataset("rlds", aid, tmp_path / "exported", root=root, progress=False)
    back = rlds_steps(tfds, out)
    assert len(back) == len(src)
    for x, y in zip(src, back):
        assert len(x) == len(y)
        for s1, s2 in zip(x, y):
            for k in ("action", "reward", "discount", "is_first", "is_last", "is_terminal"):
                np.testing.assert_array_equal(s1[k], s2[k])
            for k in ("pos", "pixels"):
                np.testing.assert_array_equal(s1["observation"][k], s2["observation"][k])


def damage(d: Path, how: str) -> Path:
    shard = d / "toy-train.tfrecord-00001"
    data = bytearray(shard.read_bytes())
    if how == "truncated":
        shard.write_bytes(bytes(data[: len(data) - 40]))
    else:  # a wrong CRC: one byte of the first record's data flipped
        data[20] ^= 0xFF
        shard.write_bytes(bytes(data))
    return shard


@pytest.mark.parametrize("how,says", [("truncated", "record 2 (train episode 5): DataLossError: truncated record at"), ("crc", "record 0 (train episode 3): DataLossError: corrupted record at 12")])
def test_a_damaged_rlds_shard_names_the_shard_and_record_and_leaves_no_archive(root, tmp_path, how, says):
    d = rlds_dataset(tmp_path / "rlds")
    shard = damage(d, how)
    with pytest.raises(ImportError_) as e:
        import_dataset("rlds", d, root=root, progress=False)
    text = str(e.value)
    assert str(shard) in text and says in text, text
    nothing_left(root)


def test_an_rlds_episode_with_no_steps_is_refused(root, tmp_path):
    d = rlds_dataset(tmp_path / "rlds", empty_at=4)
    with pytest.raises(ImportError_) as e:
        import_dataset("rlds", d, root=root, progress=False)
    assert "toy-train.tfrecord-00001 record 1 (train episode 4): an episode with no steps" in str(e.value), str(e.value)
    nothing_left(root)
