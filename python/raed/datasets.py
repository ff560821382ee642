"""Import the field's datasets into raed archives, and export archives
back: ``raed import FORMAT SOURCE`` and ``raed export FORMAT ARCHIVE DEST``
run this module.

Formats, each read and written by its maintainers' own library:

- ``d4rl``: a D4RL-layout HDF5 file (``observations``, ``actions``,
  ``rewards``, ``terminals``, ``timeouts``, optional ``next_observations``
  and ``infos/*``), read with h5py;
- ``minari``: a Minari dataset directory (``data/main_data.hdf5`` and
  ``data/metadata.json``, or its ``data`` directory), read and written
  with Minari itself;
- ``rlds``: a TFDS dataset directory of RLDS episodes (TFRecord shards,
  ``dataset_info.json``, ``features.json``: what TFDS and envlogger write
  and RL Unplugged publishes), read with ``tfds.builder_from_directory``
  and written with TFDS's ``SequentialWriter``; TensorFlow and TFDS live
  in ``.deps/rlds/py`` (``scripts/setup.sh --rlds``, or ``--test``).

Each episode becomes a raed episode of T + 1 steps (the RLDS convention:
step t holds o_t, a_t, r_t and the discount after a_t; the last step holds
only the final observation), terminal or truncated as the source says.
An import streams one episode at a time (memory stays bounded; a D4RL
episode larger than the budget goes in parts, `_Parts`), writes a
new archive in a staging directory and moves it into the root only once
it is complete and sealed: bad input (missing keys, mismatched lengths,
NaN rewards, an episode with no steps, unknown dtypes) is an error naming
the file and the record, and leaves nothing behind.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import time
from pathlib import Path
from typing import Any, Iterable, Iterator, Sequence

import numpy as np

from . import _raed
from .core import Archive, dtype_name

FORMATS = ("d4rl", "minari", "rlds")
EXPORTS = ("minari", "rlds")


class ImportError_(ValueError):
    """Bad input: the message names the file and the record."""


class _Parts:
    """An episode too large to hold whole, read in parts: ``read(a, b)``
    gives its steps ``a..b-1`` (of ``steps``) as an `_Episode` with
    ``discount`` (every array b - a rows), at most ``per`` steps at once."""

    def __init__(self, read: Any, steps: int, per: int):
        self.read, self.steps, self.per = read, steps, per


class _Episode:
    """One episode in raed's layout: ``obs`` maps each field to T + 1
    values, ``action`` has T rows, ``reward`` T, and how it ended. With
    ``discount`` (RLDS), every array has all T + 1 rows of the source (its
    last step's action, reward and discount are the source's padding)."""

    def __init__(self, obs: dict[str, np.ndarray], action: np.ndarray, reward: np.ndarray, terminal: bool, discount: np.ndarray | None = None):
        self.obs, self.action, self.reward, self.terminal, self.discount = obs, action, reward, terminal, discount


def _field_name(key: str) -> str:
    name = "".join(c if c.isalnum() or c == "_" else "_" for c in key)
    return name if name and not name[0].isdigit() else f"f_{name}"


def _parse_fields(text: str | None) -> list[tuple[str, str]] | None:
    """``--fields obs=observations,qpos=infos/qpos`` (raed name = the
    source's key; a key alone keeps its name)."""
    if not text:
        return None
    out = []
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        name, _, key = part.partition("=")
        out.append((name.strip(), key.strip()) if key else (_field_name(name.strip()), name.strip()))
    return out


def _parse_episodes(text: str | None) -> range | None:
    """``--episodes N`` (the first N) or ``A:B`` (episodes A to B-1)."""
    if not text:
        return None
    try:
        if ":" in text:
            a, b = text.split(":", 1)
            r = range(int(a or 0), int(b) if b else sys.maxsize)
        else:
            r = range(0, int(text))
    except ValueError:
        raise ImportError_(f"--episodes {text!r}: give N (the first N) or A:B") from None
    if r.start < 0 or r.stop <= r.start:
        raise ImportError_(f"--episodes {text!r}: an empty or negative range")
    return r


def _check_dtype(where: str, a: np.ndarray) -> np.ndarray:
    if a.dtype == np.bool_:
        return a.astype(np.uint8)
    try:
        dtype_name(a.dtype)
    except ValueError:
        raise ImportError_(f"{where}: dtype {a.dtype} has no raed column type (u8, i8, u16, i16, i32, i64, f32, f64)") from None
    return a


class _Sink:
    """The archive being written, its schema fixed by the first episode."""

    def __init__(self, root: Path, info: dict[str, Any], source: dict[str, Any]):
        self.root, self.info, self.source = root, info, source
        self.w: Any = None
        self.columns: list[tuple[str, np.dtype, tuple[int, ...]]] = []
        self.episodes = self.steps = 0

    def _open(self, ep: _Episode, where: str) -> None:
        obs = [(k, v.dtype, v.shape[1:]) for k, v in ep.obs.items()]
        act = (ep.action.dtype, ep.action.shape[1:])
        rew = ep.reward.shape[1:]
        text = ",".join(f"{k}:{dtype_name(d)}[{','.join(map(str, s))}]" for k, d, s in obs)
        text += f";action:{dtype_name(act[0])}[{','.join(map(str, act[1]))}];reward:f32[{','.join(map(str, rew))}]"
        try:
            self.w = _raed.ArchiveWriter(str(self.root), json.dumps(self.info), text, json.dumps(self.source))
        except ValueError as e:
            raise ImportError_(f"{where}: {e}") from None
        self.columns = [(k, np.dtype(d), tuple(s)) for k, d, s in obs] + [("action", np.dtype(act[0]), tuple(act[1])), ("reward", np.dtype(np.float32), tuple(rew)), ("discount", np.dtype(np.float32), ())]

    def add_parts(self, parts: _Parts, where: str) -> None:
        """Archives an episode part by part (memory: one part)."""
        for a in range(0, parts.steps, parts.per):
            b = min(a + parts.per, parts.steps)
            self.add(parts.read(a, b), where, at=a, last=b == parts.steps)

    def add(self, ep: _Episode, where: str, at: int = 0, last: bool = True) -> None:
        """Archives an episode, or its part of steps ``at..`` (with
        ``discount``): the episode ends with the part that is ``last``."""
        full = ep.discount is not None
        t = len(ep.reward) - 1 if full else len(ep.reward)
        if t < 0 or (t == 0 and not full):
            raise ImportError_(f"{where}: an episode with no steps")
        if full and (len(ep.action) != t + 1 or len(ep.discount) != t + 1):
            raise ImportError_(f"{where}: {len(ep.action)} actions and {len(ep.discount)} discounts for {t + 1} steps")
        elif not full and len(ep.action) != t:
            raise ImportError_(f"{where}: {len(ep.action)} actions for {t} rewards")
        for k, v in ep.obs.items():
            if len(v) != t + 1:
                raise ImportError_(f"{where}: observation {k!r} has {len(v)} values for {t} steps (want {t + 1})")
        bad = ~np.isfinite(np.asarray(ep.reward, dtype=np.float64))
        if bad.any():
            i = int(np.argwhere(bad)[0][0])
            raise ImportError_(f"{where}: reward at step {at + i} is {ep.reward[i]}")
        if self.w is None:
            self._open(ep, where)
        pad = lambda a, rows: np.concatenate([a, np.zeros((rows,) + a.shape[1:], a.dtype)])  # noqa: E731
        if full:
            values = {**ep.obs, "action": ep.action, "reward": ep.reward.astype(np.float32), "discount": ep.discount.astype(np.float32)}
        else:
            discount = np.ones(t + 1, np.float32)
            if ep.terminal:
                discount[t - 1] = 0.0
            values = {**ep.obs, "action": pad(ep.action, 1), "reward": pad(ep.reward.astype(np.float32), 1), "discount": discount}
        cols = []
        for name, dtype, shape in self.columns:
            v = values.get(name)
            if v is None:
                raise ImportError_(f"{where}: no {name!r}, which the first episode had")
            if v.dtype != dtype or v.shape[1:] != shape:
                raise ImportError_(f"{where}: {name!r} is {v.dtype}{list(v.shape[1:])}, the first episode's was {dtype}{list(shape)}")
            cols.append(np.ascontiguousarray(v).reshape(-1).view(np.uint8))
        try:
            self.w.append_episode(cols, t + 1, bool(ep.terminal), at, last)
        except ValueError as e:
            raise ImportError_(f"{where}: {e}") from None
        self.episodes += last
        self.steps += t + 1

    def seal(self) -> str:
        if self.w is None:
            raise ImportError_(f"{self.source['path']}: no episodes to import")
        return self.w.seal()

    def abort(self) -> None:
        if self.w is not None:
            self.w.abort()


def _pick(available: dict[str, str], fields: list[tuple[str, str]] | None, where: str) -> list[tuple[str, str]]:
    """(raed name, source key) of the observation fields taken."""
    if fields is None:
        return [(_field_name(n), k) for n, k in available.items()]
    for name, key in fields:
        if key not in available.values():
            raise ImportError_(f"{where}: no observation {key!r} (it has {', '.join(available.values())})")
        if _field_name(name) != name or name in ("action", "reward", "discount", "flags"):
            raise ImportError_(f"--fields: {name!r} is not a usable field name (letters, digits, _; not action, reward, discount, flags)")
    return fields


# -- D4RL ---------------------------------------------------------------


def _memory() -> int:
    """This machine's memory in bytes (0 when it cannot be read)."""
    try:
        return os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError):
        return 0


def _budget() -> int:
    """Bytes an import holds at once: ``$RAED_IMPORT_BUDGET`` (bytes), else
    a quarter of the machine's memory (0: no bound known)."""
    v = os.environ.get("RAED_IMPORT_BUDGET", "").strip()
    if v:
        try:
            b = int(v)
        except ValueError:
            b = 0
        if b < 1:
            raise ImportError_(f"RAED_IMPORT_BUDGET={v!r}: a number of bytes, at least 1")
        return b
    return _memory() // 4


def _steps_per_part(where: str, steps: int, datasets: Iterable[Any]) -> int | None:
    """How many steps of an episode are read at once: None when it fits
    whole in the budget, else a part's steps (before any of it is read: a
    file may claim an episode of any size). A step too large for the
    budget on its own is refused."""
    row = sum(int(np.prod(d.shape[1:], dtype=np.int64)) * d.dtype.itemsize for d in datasets)
    # Read once, converted to float32 and padded once more: about twice.
    budget = _budget()
    if not budget or 2 * row * steps <= budget:
        return None
    if 2 * row > budget:
        raise ImportError_(f"{where}: one step takes {row / 2**30:.1f} GiB, and raed imports at most {budget / 2**31:.1f} GiB at a time on this machine (with its copies, a quarter of the memory, or $RAED_IMPORT_BUDGET); nothing was imported")
    return budget // (2 * row)


def _d4rl_episodes(path: Path, fields: list[tuple[str, str]] | None, take: range | None) -> tuple[Iterator[tuple[str, _Episode]], dict[str, Any]]:
    import h5py

    try:
        f = h5py.File(path, "r")
    except (OSError, ValueError) as e:
        raise ImportError_(f"{path}: not a readable HDF5 file ({e})") from None
    where = str(path)
    for key in ("observations", "actions", "rewards", "terminals"):
        if key not in f:
            f.close()
            raise ImportError_(f"{where}: no {key!r} dataset (D4RL has observations, actions, rewards, terminals, timeouts)")
    n = len(f["rewards"])
    avail = {"observation": "observations"}
    if "infos" in f and isinstance(f["infos"], h5py.Group):
        for k, v in f["infos"].items():
            if isinstance(v, h5py.Dataset):
                avail[_field_name(k)] = f"infos/{k}"
    picked = _pick(avail, fields, where) if fields is not None else [("observation", "observations")]
    keys = ["actions", "terminals"] + (["timeouts"] if "timeouts" in f else []) + (["next_observations"] if "next_observations" in f else []) + [k for _, k in picked]
    for k in keys:
        if (rows := len(f[k])) != n:
            f.close()
            raise ImportError_(f"{where}: {k!r} has {rows} rows, 'rewards' has {n}")
    # Episode boundaries from the flags alone (N bytes; the data stays on disk).
    ends = np.asarray(f["terminals"][:], dtype=bool)
    term = ends.copy()
    if "timeouts" in f:
        ends |= np.asarray(f["timeouts"][:], dtype=bool)
    stops = list(np.flatnonzero(ends))
    if not stops or stops[-1] != n - 1:
        stops.append(n - 1)  # the file ends mid-episode: truncated there
    has_next = "next_observations" in f
    source = {"format": "d4rl", "path": str(path.resolve()), "episodes": "all", "fields": {name: key for name, key in picked}}
    for attr in ("dataset", "name", "env_name"):
        if attr in f.attrs:
            source["dataset"] = str(f.attrs[attr])
            break
    for attr in ("version", "license"):
        if attr in f.attrs:
            source[attr] = str(f.attrs[attr])

    def part(w: str, i: int, j: int, t: int, terminal: bool, a: int, b: int) -> _Episode:
        """Steps a..b-1 of the episode of rows i..j-1 (t transitions kept),
        as the whole episode's reading below lays them out."""
        rows = min(b, j - i)
        ends = b == t + 1
        obs = {}
        for name, key in picked:
            o = _check_dtype(f"{where}: {key}", np.asarray(f[key][i + a : i + rows]))
            if ends and t == j - i:
                # The state after the last transition (see below).
                if key == "observations" and has_next:
                    last = _check_dtype(f"{where}: next_observations", np.asarray(f["next_observations"][j - 1 : j])).astype(o.dtype)
                else:
                    last = _check_dtype(f"{where}: {key}", np.asarray(f[key][j - 1 : j]))
                o = np.concatenate([o, last])
            obs[name] = o
        act = _check_dtype(f"{where}: actions", np.asarray(f["actions"][i + a : i + min(b, t)]))
        rew = np.asarray(f["rewards"][i + a : i + min(b, t)])
        if rew.dtype.kind not in "fiu":
            raise ImportError_(f"{w}: rewards of dtype {rew.dtype}")
        rew = rew.astype(np.float32)
        if ends:
            act = np.concatenate([act, np.zeros((1,) + act.shape[1:], act.dtype)])
            rew = np.concatenate([rew, np.zeros((1,) + rew.shape[1:], rew.dtype)])
        discount = np.ones(b - a, np.float32)
        if terminal and a <= t - 1 < b:
            discount[t - 1 - a] = 0.0
        return _Episode(obs, act, rew, terminal, discount)

    def episodes() -> Iterator[tuple[str, _Episode | _Parts]]:
        try:
            start = 0
            for e, stop in enumerate(stops):
                i, j = start, int(stop) + 1  # transitions i..j-1
                start = j
                if take is not None and e not in take:
                    if e >= take.stop:
                        break
                    continue
                w = f"{where}: episode {e} (rows {i}..{j - 1})"
                terminal = bool(term[j - 1])
                # Transitions kept: a timeout's last one has no next
                # observation without next_observations (see below).
                t = j - i if (terminal or has_next) else j - i - 1
                per = _steps_per_part(w, t + 1, [f[k] for k in keys if k not in ("terminals", "timeouts")] + [f["rewards"]])
                if per is not None:
                    yield w, _Parts(lambda a, b, i=i, j=j, t=t, terminal=terminal, w=w: part(w, i, j, t, terminal, a, b), t + 1, per)
                    continue
                obs = {}
                for name, key in picked:
                    o = _check_dtype(f"{where}: {key}", np.asarray(f[key][i:j]))
                    if key == "observations" and has_next:
                        last = _check_dtype(f"{where}: next_observations", np.asarray(f["next_observations"][j - 1 : j]))
                        o = np.concatenate([o, last.astype(o.dtype)])
                    elif terminal or has_next:
                        # The state after the last transition is not in the
                        # file (a terminal state, never bootstrapped from:
                        # discount 0; or an info field): its last value again.
                        o = np.concatenate([o, o[-1:]])
                    obs[name] = o
                act = _check_dtype(f"{where}: actions", np.asarray(f["actions"][i:j]))
                rew = np.asarray(f["rewards"][i:j])
                if rew.dtype.kind not in "fiu":
                    raise ImportError_(f"{w}: rewards of dtype {rew.dtype}")
                if not has_next and not terminal:
                    # A timeout's next observation is the next episode's
                    # reset: unknown. Its last transition is dropped (as
                    # D4RL's own qlearning_dataset drops it).
                    act, rew = act[:-1], rew[:-1]
                yield w, _Episode(obs, act, rew, terminal)
        finally:
            f.close()

    return episodes(), source


# -- Minari -------------------------------------------------------------


def _minari_dir(path: Path) -> Path:
    for p in (path, path / "data"):
        if (p / "metadata.json").is_file():
            return p
    raise ImportError_(f"{path}: not a Minari dataset (no metadata.json in it or in its data/ directory)")


def _flatten(prefix: str, value: Any, where: str) -> dict[str, np.ndarray]:
    if isinstance(value, dict):
        out = {}
        for k, v in value.items():
            out.update(_flatten(f"{prefix}/{k}" if prefix else str(k), v, where))
        return out
    if isinstance(value, (tuple, list)):
        raise ImportError_(f"{where}: tuple observation spaces are not supported")
    return {prefix or "observation": np.asarray(value)}


def _minari_episodes(path: Path, fields: list[tuple[str, str]] | None, take: range | None) -> tuple[Iterator[tuple[str, _Episode]], dict[str, Any]]:
    import minari

    d = _minari_dir(path)
    try:
        ds = minari.MinariDataset(d)
    except Exception as e:  # noqa: BLE001 - Minari raises many kinds
        raise ImportError_(f"{d}: Minari cannot open it: {e}") from None
    meta = ds.storage.metadata
    where = str(d)
    total = ds.total_episodes
    source = {"format": "minari", "path": str(path.resolve()), "episodes": "all", "dataset": meta.get("dataset_id"), "version": meta.get("minari_version")}
    if meta.get("license"):
        source["license"] = str(meta["license"])
    source = {k: v for k, v in source.items() if v is not None}
    picked: list[tuple[str, str]] = []

    def episodes() -> Iterator[tuple[str, _Episode]]:
        nonlocal picked
        ids = range(total) if take is None else range(take.start, min(take.stop, total))
        for e in ids:
            w = f"{where}: episode {e}"
            try:
                ep = next(iter(ds.iterate_episodes([e])))
            except Exception as ex:  # noqa: BLE001
                raise ImportError_(f"{w}: Minari cannot read it: {ex}") from None
            flat = _flatten("", ep.observations, w)
            if not picked:
                picked = _pick({_field_name(k): k for k in flat}, fields, where)
                source["fields"] = {n: k for n, k in picked}
            obs = {}
            for name, key in picked:
                if key not in flat:
                    raise ImportError_(f"{w}: no observation {key!r}")
                obs[name] = _check_dtype(f"{w}: observation {key}", flat[key])
            act = ep.actions
            if isinstance(act, dict):
                raise ImportError_(f"{w}: dict action spaces are not supported")
            act = _check_dtype(f"{w}: actions", np.asarray(act))
            if act.ndim == 1 and act.dtype.kind in "iu":
                act = act.astype(np.int64)  # a Discrete space: one integer per step
            terms, truncs = np.asarray(ep.terminations, bool), np.asarray(ep.truncations, bool)
            if len(terms) and terms[:-1].any():
                raise ImportError_(f"{w}: terminated at step {int(np.flatnonzero(terms)[0])}, before its last step")
            yield w, _Episode(obs, act, np.asarray(ep.rewards), bool(len(terms) and terms[-1]))

    return episodes(), source


# -- RLDS ---------------------------------------------------------------


def _tfds() -> Any:
    """TFDS (and TensorFlow) from .deps/rlds/py (or ``$RAED_RLDS_PATH``),
    after this environment's own packages so that they keep precedence."""
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
    try:
        import tensorflow_datasets as tfds

        return tfds
    except ImportError:
        pass
    extra = os.environ.get("RAED_RLDS_PATH") or str(Path(__file__).resolve().parents[2] / ".deps" / "rlds" / "py")
    if not Path(extra, "tensorflow_datasets").is_dir():
        raise ImportError_(f"RLDS needs TensorFlow Datasets, which is not installed (scripts/setup.sh --rlds installs it into .deps/rlds/py; or set RAED_RLDS_PATH)")
    sys.path.append(extra)
    import tensorflow_datasets as tfds

    return tfds


def _rlds_dir(path: Path) -> Path:
    if (path / "dataset_info.json").is_file():
        return path
    versions = sorted((p for p in path.iterdir() if (p / "dataset_info.json").is_file()), key=lambda p: [int(x) if x.isdigit() else 0 for x in p.name.split(".")]) if path.is_dir() else []
    if not versions:
        raise ImportError_(f"{path}: not a TFDS dataset directory (no dataset_info.json in it or in a version directory under it)")
    return versions[-1]


def _rlds_episodes(path: Path, fields: list[tuple[str, str]] | None, take: range | None, split: str | None) -> tuple[Iterator[tuple[str, _Episode]], dict[str, Any]]:
    tfds = _tfds()
    d = _rlds_dir(path)
    where = str(d)
    try:
        b = tfds.builder_from_directory(str(d))
    except Exception as e:  # noqa: BLE001 - TFDS raises many kinds
        raise ImportError_(f"{d}: TFDS cannot open it: {e}") from None
    if "steps" not in b.info.features:
        raise ImportError_(f"{d}: not RLDS (its episodes have no 'steps')")
    splits = list(b.info.splits.keys())
    split = split or ("train" if "train" in splits else (splits[0] if splits else None))
    if split not in splits:
        raise ImportError_(f"{d}: no split {split!r} (it has {', '.join(splits)})")
    source = {"format": "rlds", "path": str(path.resolve()), "episodes": "all", "dataset": f"{b.info.name}/{split}", "version": str(b.info.version)}
    lic = getattr(getattr(b.info, "redistribution_info", None), "license", "")
    if lic:
        source["license"] = str(lic)
    picked: list[tuple[str, str]] = []
    si = b.info.splits[split]
    bounds = np.cumsum([0] + list(si.shard_lengths))

    def shard_of(e: int) -> str:
        """The shard file and record of episode e (files are read in order)."""
        k = int(np.searchsorted(bounds, e, side="right")) - 1
        if 0 <= k < len(si.filenames):
            return f"{d / si.filenames[k]} record {e - int(bounds[k])}"
        return f"{split} episode {e}"

    def episodes() -> Iterator[tuple[str, _Episode]]:
        nonlocal picked
        ds = b.as_dataset(split=split, shuffle_files=False)
        # Each episode's steps as one batch of arrays (one tensor per key,
        # not one per step: some 70 times faster).
        ds = ds.map(lambda ep: {"steps": ep["steps"].batch(1 << 31)})
        if take is not None:
            ds = ds.skip(take.start).take(take.stop - take.start if take.stop != sys.maxsize else -1)
        it = iter(tfds.as_numpy(ds))
        e = take.start if take is not None else 0
        while True:
            w = f"{shard_of(e)} ({split} episode {e})"
            try:
                ep = next(it)
                steps = list(ep["steps"])  # [] or [every step, batched]
            except StopIteration:
                return
            except Exception as ex:  # noqa: BLE001 - a truncated shard, a wrong CRC, ...
                msg = str(ex).strip().splitlines()[0] if str(ex).strip() else ""
                msg = re.sub(r"\{\{function_node [^}]*\}\}\s*|\s*\[Op:[^\]]*\].*$", "", msg)
                raise ImportError_(f"{w}: {type(ex).__name__}: {msg}") from None
            if not steps:
                raise ImportError_(f"{w}: an episode with no steps")
            st = steps[0]
            for k in ("observation", "action", "reward", "discount", "is_first", "is_last", "is_terminal"):
                if k not in st:
                    raise ImportError_(f"{w}: its steps have no {k!r}")
            col = lambda k: np.asarray(st[k])  # noqa: E731
            first, last, term = col("is_first"), col("is_last"), col("is_terminal")
            n = len(first)
            if not first[0] or first[1:].any() or not last[-1] or last[:-1].any() or term[:-1].any():
                raise ImportError_(f"{w}: is_first/is_last/is_terminal do not mark one episode of {n} steps")
            flat = _flatten("", st["observation"], w)
            if not picked:
                picked = _pick({_field_name(k): k for k in flat}, fields, where)
                source["fields"] = {nm: k for nm, k in picked}
            for nm, k in picked:
                if k not in flat:
                    raise ImportError_(f"{w}: no observation {k!r}")
            obs = {nm: _check_dtype(f"{w}: observation {k}", flat[k]) for nm, k in picked}
            act = _check_dtype(f"{w}: action", col("action"))
            yield w, _Episode(obs, act, col("reward"), bool(term[-1]), discount=col("discount"))
            e += 1

    return episodes(), source


# -- import / export ----------------------------------------------------


def import_dataset(
    fmt: str,
    source: str | os.PathLike,
    *,
    root: str | os.PathLike | None = None,
    name: str | None = None,
    tags: Sequence[str] = (),
    task: str = "",
    fields: str | None = None,
    episodes: str | None = None,
    split: str | None = None,
    progress: bool = True,
) -> str:
    """Imports a dataset into a new sealed archive under ``root`` (the
    CLI's default root); returns the archive's id. ``fields``:
    ``name=key,...`` selects and renames observation fields; ``episodes``:
    ``N`` or ``A:B``."""
    if fmt not in FORMATS:
        raise ImportError_(f"unknown format {fmt!r}: raed imports {', '.join(FORMATS)}")
    path = Path(source)
    if not path.exists():
        raise ImportError_(f"{path}: no such file or directory")
    root = Path(root) if root is not None else Path(_raed.default_root())
    take = _parse_episodes(episodes)
    picked = _parse_fields(fields)
    if fmt == "rlds":
        eps, src = _rlds_episodes(path, picked, take, split)
    else:
        eps, src = (_d4rl_episodes if fmt == "d4rl" else _minari_episodes)(path, picked, take)
    if take is not None:
        src["episodes"] = f"{take.start}..{take.stop if take.stop != sys.maxsize else ''}"
    info = {"name": name or f"{fmt}-{path.stem if path.is_file() else path.name}", "task": task, "algorithm": "", "seed": 0, "tags": list(tags) + [f"import={fmt}"], "sources": []}
    sink = _Sink(root, info, src)
    t0 = last = time.monotonic()
    try:
        for where, ep in eps:
            sink.source = src
            if isinstance(ep, _Parts):
                sink.add_parts(ep, where)
            else:
                sink.add(ep, where)
            now = time.monotonic()
            if progress and now - last > 2.0:
                print(f"raed import: {sink.episodes} episodes, {sink.steps} steps ({sink.steps / (now - t0):.0f} steps/s)", file=sys.stderr)
                last = now
        archive = sink.seal()
    except BaseException:
        sink.abort()
        raise
    if progress:
        print(f"raed import: {sink.episodes} episodes, {sink.steps} steps into archive {archive}", file=sys.stderr)
    return archive


def _episodes_of(a: Archive) -> Iterable[tuple[dict[str, np.ndarray], np.ndarray, np.ndarray, bool]]:
    cols = {f: a.column(f) for f in list(a.schema.observations) + ["action", "reward"]}
    for e in a.episodes():
        s, n = e["first_step"], e["length"]
        obs = {k: np.asarray(cols[k][s : s + n]) for k in a.schema.observations}
        yield obs, np.asarray(cols["action"][s : s + n - 1]), np.asarray(cols["reward"][s : s + n - 1]), e["terminal"]


def export_dataset(fmt: str, archive: str, dest: str | os.PathLike, *, root: str | os.PathLike | None = None, dataset_id: str | None = None, progress: bool = True) -> Path:
    """Writes an archive as a dataset others' tools load, in chunks of
    episodes: ``minari``, a Minari dataset ``dest/<namespace>/<name>-v0``
    (``minari.load_dataset`` with ``MINARI_DATASETS_PATH=dest``;
    ``dataset_id`` default ``raed/<archive name>-v0``); ``rlds``, a TFDS
    dataset ``dest/<name>/1.0.0`` of RLDS episodes
    (``tfds.builder_from_directory``; ``dataset_id`` the name)."""
    if fmt not in EXPORTS:
        raise ImportError_(f"unknown export format {fmt!r}: raed exports {', '.join(EXPORTS)}")
    root = Path(root) if root is not None else Path(_raed.default_root())
    a = Archive.find(root, archive)
    if fmt == "rlds":
        return _export_rlds(a, Path(dest), dataset_id, progress)
    return _export_minari(a, Path(dest), dataset_id, progress)


def _export_rlds(a: Archive, dest: Path, name: str | None, progress: bool) -> Path:
    tfds = _tfds()
    from tensorflow_datasets.rlds import rlds_base

    name = name or _field_name(a.meta["experiment"]["name"]).lower()
    if not name.replace("_", "").isalnum():
        raise ImportError_(f"--dataset-id {name!r}: TFDS names are letters, digits and _")
    out = dest / name / "1.0.0"
    if out.exists():
        raise ImportError_(f"{out} exists: give another DEST or --dataset-id")
    out.mkdir(parents=True)
    t = lambda d, s: tfds.features.Tensor(shape=tuple(s), dtype=d)  # noqa: E731
    fields = a.schema.observations
    obs_info = {k: t(d, s) for k, (d, s) in fields.items()} if len(fields) > 1 else t(*next(iter(fields.values())))
    cfg = rlds_base.DatasetConfig(
        name=name,
        description=f"raed archive {a.id} ({a.meta['experiment']['name']}, task {a.meta['experiment'].get('task') or '?'})",
        observation_info=obs_info,
        action_info=t(*a.schema.action),
        reward_info=t(np.float32, a.schema.reward_shape),
        discount_info=np.float32,
    )
    ident = tfds.core.dataset_info.DatasetIdentity(name=name, version=tfds.core.Version("1.0.0"), data_dir=str(out), module_name="")
    w = tfds.core.SequentialWriter(ds_info=rlds_base.build_info(cfg, ident), max_examples_per_shard=1000)
    w.initialize_splits(["train"])
    cols = {f: a.column(f) for f in list(fields) + ["action", "reward", "discount", "flags"]}
    chunk, count = [], 0
    for e in a.episodes():
        s, n = e["first_step"], e["length"]
        flags = np.asarray(cols["flags"][s : s + n])
        steps = []
        for i in range(n):
            o = {k: np.asarray(cols[k][s + i]) for k in fields}
            steps.append(
                {
                    "observation": o if len(fields) > 1 else next(iter(o.values())),
                    "action": np.asarray(cols["action"][s + i]),
                    "reward": np.asarray(cols["reward"][s + i]),
                    "discount": np.float32(cols["discount"][s + i]),
                    "is_first": bool(flags[i] & 1),
                    "is_last": bool(flags[i] & 2),
                    "is_terminal": bool(flags[i] & 4),
                }
            )
        chunk.append({"steps": steps})
        count += 1
        if len(chunk) == 64:
            w.add_examples({"train": chunk})
            chunk = []
    if chunk:
        w.add_examples({"train": chunk})
    w.close_all()
    if progress:
        print(f"raed export: {count} episodes of archive {a.id} into {out} (RLDS, split train)", file=sys.stderr)
    return out


def _export_minari(a: Archive, dest: Path, dataset_id: str | None, progress: bool) -> Path:
    import gymnasium as gym
    import minari  # noqa: F401 - the storage below is Minari's
    from minari.data_collector.episode_buffer import EpisodeBuffer
    from minari.dataset.minari_storage import MinariStorage

    name = _field_name(a.meta["experiment"]["name"]).replace("_", "-").strip("-") or "archive"
    dataset_id = dataset_id or f"raed/{name}-v0"
    obs_fields = a.schema.observations
    if not obs_fields:
        raise ImportError_(f"archive {a.id}: no observation fields")

    def box(dtype: np.dtype, shape: tuple[int, ...]) -> Any:
        if dtype.kind == "f":
            return gym.spaces.Box(-np.inf, np.inf, shape, dtype)
        info = np.iinfo(dtype)
        return gym.spaces.Box(info.min, info.max, shape, dtype)

    dict_obs = len(obs_fields) > 1
    obs_space = gym.spaces.Dict({k: box(d, s) for k, (d, s) in obs_fields.items()}) if dict_obs else box(*next(iter(obs_fields.values())))
    act_space = box(*a.schema.action)
    ns, _, rest = dataset_id.rpartition("/")
    path = dest / dataset_id / "data"
    if path.exists():
        raise ImportError_(f"{path} exists: give another DEST or --dataset-id")
    path.parent.mkdir(parents=True, exist_ok=True)
    storage = MinariStorage.new(path, observation_space=obs_space, action_space=act_space, jpeg_encoding=False)
    storage.update_metadata(
        {
            "dataset_id": dataset_id,
            "algorithm_name": a.meta["experiment"].get("algorithm") or "unknown",
            "description": f"raed archive {a.id} ({a.meta['experiment']['name']}, task {a.meta['experiment'].get('task') or '?'})",
            "minari_version": minari.__version__,
        }
    )
    if ns and not (dest / ns / "namespace_metadata.json").exists():
        (dest / ns / "namespace_metadata.json").write_text(json.dumps({}))
    chunk: list[Any] = []
    count = 0
    for i, (obs, act, rew, terminal) in enumerate(_episodes_of(a)):
        t = len(rew)
        if t == 0:
            continue  # a one-step episode has no transition to give
        o = obs if dict_obs else next(iter(obs.values()))
        terms = np.zeros(t, bool)
        terms[-1] = terminal
        rew1 = rew.reshape(t, -1)[:, 0] if rew.ndim > 1 else rew
        chunk.append(EpisodeBuffer(id=i, observations=o, actions=act, rewards=rew1.astype(np.float64), terminations=terms, truncations=~terms & (np.arange(t) == t - 1), infos={}))
        count += 1
        if len(chunk) == 64:
            storage.update_episodes(chunk)
            chunk = []
    if chunk:
        storage.update_episodes(chunk)
    if progress:
        print(f"raed export: {count} episodes of archive {a.id} into {path.parent} (dataset id {dataset_id})", file=sys.stderr)
    return path.parent


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="raed", description="Import datasets into raed archives, and export archives.")
    p.add_argument("--root", default=None, help="data root (default: the CLI's)")
    sub = p.add_subparsers(dest="command", required=True)
    i = sub.add_parser("import", help="a dataset into a new sealed archive")
    i.add_argument("format", choices=FORMATS)
    i.add_argument("source")
    i.add_argument("--name")
    i.add_argument("--tags", default="", help="comma-separated")
    i.add_argument("--task", default="")
    i.add_argument("--fields", help="name=key,... (select and rename observation fields)")
    i.add_argument("--episodes", help="N (the first N) or A:B")
    i.add_argument("--split", help="rlds: the split (default: train, else the first)")
    i.add_argument("-q", "--quiet", action="store_true")
    e = sub.add_parser("export", help="an archive as a dataset")
    e.add_argument("format", choices=EXPORTS)
    e.add_argument("archive", help="id, unique id prefix or experiment name")
    e.add_argument("dest")
    e.add_argument("--dataset-id", help="minari: namespace/name-v0; rlds: the dataset's name")
    e.add_argument("-q", "--quiet", action="store_true")
    for sp in (i, e):
        # `raed import d4rl FILE --root X`: the root after the command too,
        # as every other raed command takes it.
        sp.add_argument("--root", default=argparse.SUPPRESS, help="data root (default: the CLI's)")
    a = p.parse_args(argv)
    try:
        if a.command == "import":
            tags = [t for t in a.tags.split(",") if t]
            print(import_dataset(a.format, a.source, root=a.root, name=a.name, tags=tags, task=a.task, fields=a.fields, episodes=a.episodes, split=a.split, progress=not a.quiet))
        else:
            print(export_dataset(a.format, a.archive, a.dest, root=a.root, dataset_id=a.dataset_id, progress=not a.quiet))
    except (ImportError_, _raed.RaedError) as ex:
        print(f"raed {a.command}: {ex}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
