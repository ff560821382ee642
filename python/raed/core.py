"""Control, actors and learners of a raed daemon from Python.

Everything here calls the Rust client (``raed._raed``); this module turns
keyword arguments into its requests and its answers into Python values.
"""

from __future__ import annotations

import atexit
import functools
import json
import os
import threading
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from . import _raed

# raed's dtype names and numpy's.
_DTYPES = {
    "u8": np.uint8,
    "i8": np.int8,
    "u16": np.uint16,
    "i16": np.int16,
    "i32": np.int32,
    "i64": np.int64,
    "f32": np.float32,
    "f64": np.float64,
}
_RAED_NAME = {np.dtype(v): k for k, v in _DTYPES.items()}


def dtype_name(dtype: Any) -> str:
    """raed's name (``f32``, ``u8``, ...) of a numpy dtype."""
    if isinstance(dtype, str) and dtype in _DTYPES:
        return dtype
    d = np.dtype(dtype)
    if d not in _RAED_NAME:
        raise ValueError(f"dtype {d} has no raed column type (use one of {', '.join(_DTYPES)})")
    return _RAED_NAME[d]


def schema_text(schema: str | Mapping[str, Any]) -> str:
    """The text form of a schema given as text or as a mapping
    ``{field: (dtype, shape), ..., "action": (dtype, shape)[, "reward": shape]}``
    (observation fields in the mapping's order)."""
    if isinstance(schema, str):
        return schema
    fields, action, reward = [], None, None

    def ty(spec: Any) -> str:
        dtype, shape = spec
        return f"{dtype_name(dtype)}[{','.join(str(int(d)) for d in tuple(shape))}]"

    for name, spec in schema.items():
        if name == "action":
            action = f"action:{ty(spec)}"
        elif name == "reward":
            shape = spec[1] if isinstance(spec, tuple) and len(spec) == 2 and not isinstance(spec[0], int) else spec
            reward = f"reward:f32[{','.join(str(int(d)) for d in tuple(shape))}]"
        else:
            fields.append(f"{name}:{ty(spec)}")
    if action is None:
        raise ValueError("the schema needs an `action` entry")
    return ",".join(fields) + ";" + action + (";" + reward if reward else "")


class Schema:
    """An experiment's columns: observation fields, action, reward."""

    def __init__(self, schema: str | Mapping[str, Any] | dict):
        if isinstance(schema, dict) and "observations" in schema:
            self.json = schema
        else:
            self.json = json.loads(_raed.parse_schema(schema_text(schema)))

    @property
    def observations(self) -> dict[str, tuple[np.dtype, tuple[int, ...]]]:
        return {f["name"]: (np.dtype(_DTYPES[f["dtype"].lower()]), tuple(f["shape"])) for f in self.json["observations"]}

    @property
    def action(self) -> tuple[np.dtype, tuple[int, ...]]:
        a = self.json["action"]
        return np.dtype(_DTYPES[a["dtype"].lower()]), tuple(a["shape"])

    @property
    def reward_shape(self) -> tuple[int, ...]:
        return tuple(self.json["reward"]["shape"])

    def text(self) -> str:
        def ty(f):
            return f"{f['dtype'].lower()}[{','.join(map(str, f['shape']))}]"

        obs = ",".join(f"{f['name']}:{ty(f)}" for f in self.json["observations"])
        return f"{obs};action:{ty(self.json['action'])};reward:{ty(self.json['reward'])}"

    def __repr__(self) -> str:
        return f"Schema({self.text()!r})"

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Schema) and other.json == self.json


def _selector(text: str) -> Any:
    if text == "all":
        return "all"
    kind, _, value = text.partition(":")
    if kind == "lineage" and value:
        return {"lineage": value}
    if kind in ("names", "tags", "ids") and value:
        return {kind: value.split(",")}
    raise ValueError(f"offline={text!r}: use all, lineage:X, names:a,b, tags:a,b or ids:a,b")


def _ratio(r: Any) -> Any:
    if isinstance(r, tuple):
        return f"{int(r[0])}/{int(r[1])}"
    if isinstance(r, str):
        return r
    return float(r)


# What objects of `_one_thread` held when their last reference went on
# another thread than their own. Their connections are single-threaded:
# pyo3 would leak them there (with a warning), not close them. So they
# wait here, by owner thread, and are let go on it: at its next call into
# raed, when it ends, or at exit (the main thread).
_graves: dict[int, list[Any]] = {}
# Re-entrant: a collection inside `_bury` may finalise another one.
_graves_lock = threading.RLock()
_ends = threading.local()


class _ThreadEnd:
    """Lives in a thread's `threading.local` until the thread ends, when
    CPython lets it go on that thread: what waits for the thread goes too."""

    def __del__(self) -> None:
        try:
            _let_go_here()
        except Exception:  # at interpreter shutdown the module may be gone
            pass


def _let_go_here() -> None:
    """Lets go, on this thread, of what waits for it in `_graves`."""
    if _graves:
        with _graves_lock:
            held = _graves.pop(threading.get_ident(), None)
        del held


def _bury(obj: Any) -> None:
    """``obj``'s last reference went on a thread not its own: keeps what it
    holds for its thread (`_graves`)."""
    owner = obj.__dict__.get("_thread")
    if owner is None:
        return
    held = list(obj.__dict__.values())
    with _graves_lock:
        _graves.setdefault(owner, []).append(held)
    obj.__dict__.clear()


atexit.register(_let_go_here)


def _mine(obj: Any) -> None:
    """Raises ``RaedError`` when ``obj`` (an object of `_one_thread`) is
    used on a thread other than the one that made it; lets go first of
    what other threads let go of this thread's objects."""
    _let_go_here()
    if threading.get_ident() != obj._thread:
        name = type(obj).__name__
        raise _raed.RaedError(f"this raed.{name} belongs to thread {obj._thread_name!r}, which made it, and is used on thread {threading.current_thread().name!r}: raed's connections are single-threaded, so make one {name} in each thread that needs one (batches and their arrays may go to any thread)")


def _one_thread(cls: type) -> type:
    """Binds every object of ``cls`` to the thread that made it: its
    methods and properties called on another thread raise ``RaedError``
    saying so (iceoryx2's ports are single-threaded; pyo3 would panic).
    Batches, and their arrays, are not bound: they may go to any thread.
    One whose last reference goes on another thread is closed on its own
    thread: at that thread's next call into raed, when it ends, or at exit
    (`_graves`)."""

    def guard(f: Any) -> Any:
        @functools.wraps(f)
        def checked(self: Any, *a: Any, **k: Any) -> Any:
            _mine(self)
            return f(self, *a, **k)

        return checked

    for name, v in list(vars(cls).items()):
        if isinstance(v, property):
            setattr(cls, name, property(guard(v.fget), v.fset and guard(v.fset), doc=v.__doc__))
        elif callable(v) and (not name.startswith("_") or name in ("__next__", "__enter__", "__exit__")):
            setattr(cls, name, guard(v))
    init = cls.__init__

    @functools.wraps(init)
    def bound_init(self: Any, *a: Any, **k: Any) -> None:
        _let_go_here()
        if not hasattr(_ends, "end"):
            _ends.end = _ThreadEnd()
        self._thread = threading.get_ident()
        self._thread_name = threading.current_thread().name
        init(self, *a, **k)

    def let_go(self: Any) -> None:
        if self.__dict__.get("_thread") not in (None, threading.get_ident()):
            _bury(self)

    assert "__del__" not in vars(cls), "a class of _one_thread has no __del__ of its own"
    cls.__init__ = bound_init
    cls.__del__ = let_go
    return cls


@_one_thread
class Client:
    """A control connection to the daemon of a data root (default: the
    CLI's, ``$RAED_ROOT`` or ``~/.local/share/raed``)."""

    def __init__(self, root: str | os.PathLike | None = None):
        self.root = Path(root) if root is not None else Path(_raed.default_root())
        self._c = _raed.Client(str(self.root))

    def call(self, op: str, **fields: Any) -> Any:
        """One control request (``op`` and its fields, as the daemon's
        protocol names them); the daemon's answer as Python values."""
        return json.loads(self._c.call(json.dumps({"op": op, **fields}, allow_nan=False)))

    def create_experiment(
        self,
        name: str,
        schema: str | Mapping[str, Any] | Schema,
        *,
        offline: str | None = None,
        ratio: Any = None,
        schedule: Mapping[str, Any] | None = None,
        selection: Mapping[str, Any] | None = None,
        min_size: int | None = None,
        samples_per_insert: float | None = None,
        error_buffer: float | None = None,
        lockstep: bool = False,
        max_wait_ms: int | None = None,
        ring_capacity: int = 100_000,
        chunk_steps: int = 32,
        tags: Sequence[str] = (),
        task: str = "",
        algorithm: str = "",
        seed: int = 0,
        model_edits: Sequence[str] = (),
        action_repeat: int = 1,
    ) -> Any:
        """Creates an experiment, with the options of ``raed experiment
        create``: ``offline`` (``all``, ``lineage:ID``, ``names:a,b``,
        ``tags:a,b``, ``ids:a,b``) or a full ``selection`` (the daemon's
        JSON form, with episode filters and weights); the offline share
        ``ratio`` (``"1/2"``, ``0.5`` or ``(1, 2)``; default 1/2 with offline
        data) or a ``schedule`` (e.g. ``{"schedule": "offline_then_shared",
        "offline_batches": 1000}``); Reverb-style rate limits;
        ``model_edits`` (``rae-actor --model-set`` edits such as
        ``"body_mass:left_foot=+0.5"``) and ``action_repeat`` (control
        steps each action is held for) are recorded in the archive's
        metadata."""
        if not isinstance(schema, Schema):
            schema = Schema(schema)
        if selection is None:
            selection = {"sources": [{"archives": _selector(offline)}]} if offline else {"sources": []}
        if schedule is None:
            if selection["sources"]:
                schedule = {"schedule": "constant", "ratio": _ratio(ratio) if ratio is not None else "1/2"}
            else:
                if ratio is not None:
                    raise ValueError("ratio without offline data: give offline= or selection=")
                schedule = {"schedule": "online_only"}
        import math

        for k, v in (("samples_per_insert", samples_per_insert), ("error_buffer", error_buffer)):
            if v is not None and not (math.isfinite(v) and v > 0):
                raise ValueError(f"{k} = {v}: must be a finite number above 0")
        rate: dict[str, Any] = {"lockstep": bool(lockstep)}
        for k, v in (("min_size_to_sample", min_size), ("samples_per_insert", samples_per_insert), ("error_buffer", error_buffer), ("max_wait_ms", max_wait_ms)):
            if v is not None:
                rate[k] = v
        spec = {
            "name": name,
            "task": task,
            "algorithm": algorithm,
            "seed": int(seed),
            "tags": list(tags),
            "schema": schema.json,
            "ring_capacity": int(ring_capacity),
            "selection": dict(selection),
            "schedule": dict(schedule),
            "rate": rate,
            "chunk_steps": int(chunk_steps),
        }
        if model_edits:
            spec["model_edits"] = [str(e) for e in model_edits]
        if int(action_repeat) != 1:
            spec["action_repeat"] = int(action_repeat)
        return self.call("create_experiment", **spec)

    def close_experiment(self, name: str) -> Any:
        """Closes an experiment: open episodes end truncated, its archive is sealed.

        Closing again answers the same archive and seal, with
        ``already_closed`` set (the daemon keeps its last 64 closes)."""
        return self.call("close_experiment", name=name)

    def experiments(self) -> Any:
        return self.call("list_experiments")

    def archives(self) -> Any:
        return self.call("list_archives")

    def status(self) -> dict:
        """What the daemon is doing, as ``raed status --json`` prints it
        (parsed by the same typed status the daemon and the CLI share)."""
        return json.loads(self._c.status())

    def shutdown(self) -> Any:
        """Stops the daemon cleanly (as SIGTERM does)."""
        return self.call("shutdown")

    def writer(self, experiment: str) -> Writer:
        return Writer(self, experiment)

    def stream(self, experiment: str, **kw: Any) -> Stream:
        return Stream(self, experiment, **kw)

    def params_publisher(self, experiment: str) -> ParamsPublisher:
        return ParamsPublisher(self.root, experiment)

    def params_reader(self, experiment: str) -> ParamsReader:
        return ParamsReader(self.root, experiment)

    def archive(self, id_or_name: str) -> Archive:
        """An archive of this root by id, unique id prefix or experiment name."""
        return Archive.find(self.root, id_or_name)


def connect(root: str | os.PathLike | None = None) -> Client:
    """Connects to the daemon of ``root``; raises ``NoDaemonError`` if none runs."""
    return Client(root)


class Step(Mapping):
    """One step's columns as writable numpy views of the loaned chunk
    (zeroed). Write them in place, e.g. ``step["camera"][:] = frame``; the
    writer's next call makes them read-only."""

    __slots__ = ("_views",)

    def __init__(self, views: dict[str, np.ndarray]):
        self._views = views

    def __getitem__(self, k: str) -> np.ndarray:
        return self._views[k]

    def __setitem__(self, k: str, v: Any) -> None:
        self._views[k][...] = v

    def __iter__(self):
        return iter(self._views)

    def __len__(self) -> int:
        return len(self._views)


@_one_thread
class Writer:
    """Publishes steps of one experiment (RLDS: step t holds the
    observation, the action taken there and the reward and discount that
    followed; an episode's last step holds only the final observation).

    ``with client.writer("run-1") as w:`` closes it (waiting until the
    daemon has every step) at the end of the block.
    """

    def __init__(self, client: Client, experiment: str):
        _mine(client)
        self.experiment = experiment
        self._w = _raed.Writer(client._c, experiment)
        self.schema = Schema(json.loads(self._w.schema()))
        self._cols = [(n, np.dtype(d), tuple(s)) for n, d, s in self._w.columns()]
        self._names = [c[0] for c in self._cols]

    @property
    def columns(self) -> list[tuple[str, np.dtype, tuple[int, ...]]]:
        """(name, dtype, shape) of each column a step carries, in order."""
        return list(self._cols)

    def append(self, step: Mapping[str, Any] | None = None, /, **fields: Any) -> None:
        """Appends one step from a mapping and/or keyword arguments: every
        observation field, ``action``, ``reward`` and ``discount`` (missing
        ``action``/``reward`` are zeros, a missing ``discount`` is 1: what a
        final step, which carries only its observation, needs)."""
        if step:
            fields = {**step, **fields}
        values = []
        for name, dtype, shape in self._cols:
            v = fields.pop(name, None)
            if v is None:
                if name in ("action", "reward", "discount"):
                    v = np.ones(shape, dtype) if name == "discount" else np.zeros(shape, dtype)
                else:
                    raise ValueError(f"step without field {name!r}")
            a = np.ascontiguousarray(v, dtype=dtype)
            if a.shape != shape:
                if a.size == int(np.prod(shape, dtype=np.int64)):
                    a = a.reshape(shape)
                else:
                    raise ValueError(f"column {name}: shape {a.shape} given, the schema has {shape}")
            values.append(a)
        if fields:
            raise ValueError(f"unknown fields {sorted(fields)}; the columns are {self._names}")
        self._w.append(values)

    def step(self) -> Step:
        """Begins the next step; returns its columns to write in place."""
        return Step(dict(zip(self._names, self._w.begin_step())))

    def end_episode(self, terminal: bool = False) -> None:
        """Ends the episode at its last appended step (the final
        observation): ``terminal`` (no bootstrap) or truncated."""
        self._w.end_episode(bool(terminal))

    def flush(self) -> None:
        self._w.flush()

    def sync(self) -> None:
        """Waits until the daemon has every step sent so far."""
        self._w.sync()

    def close(self) -> None:
        self._w.close()

    @property
    def closed(self) -> bool:
        return self._w.closed

    @property
    def actor_id(self) -> int:
        return self._w.actor_id

    @property
    def episode(self) -> int:
        return self._w.episode

    @property
    def steps_sent(self) -> int:
        return self._w.steps_sent

    def set_policy_version(self, version: int | None) -> None:
        """Says which params version (``ParamsReader.version``) the policy
        acting from now on was built from, or None for a policy of no
        learner: the daemon reports how far the actors lag the newest
        (``status()["experiments"][i]["policy"]``, TensorBoard's
        ``policy/lag_*``, the metrics' ``raed_policy_lag_*``)."""
        self._w.set_policy_version(None if version is None else int(version))

    def __enter__(self) -> Writer:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


class Batch(Mapping):
    """One mixed batch, in shared memory. ``batch[name]`` is a read-only
    numpy view (no copy) valid for as long as it lives (it keeps the
    batch's memory). N-step batches hold ``obs/F``, ``next_obs/F``,
    ``action``, ``reward`` (the n-step return), ``discount``, ``steps``,
    ``source`` (0 online, k+1 offline archive k) and ``key``; the first
    ``offline`` items are offline. Prioritized streams add ``weight`` (the
    IS weight, normalised by the batch's largest) and ``prob`` (the
    probability of the item's draw within its side)."""

    __slots__ = ("_b", "_arrays", "size", "index", "offline", "online", "env_steps")

    def __init__(self, b: Any):
        self._b = b
        self._arrays = b.arrays()
        # Read once, on the stream's thread: the batch may go to any other.
        self.size: int = len(b)
        self.index: int = b.index
        self.offline: int = b.offline
        self.online: int = b.online
        self.env_steps: int = b.env_steps

    def __getitem__(self, k: str) -> np.ndarray:
        return self._arrays[k]

    def __iter__(self):
        return iter(self._arrays)

    def __len__(self) -> int:
        return len(self._arrays)

    @property
    def source(self) -> np.ndarray:
        return self._arrays["source"]

    @property
    def key(self) -> np.ndarray:
        return self._arrays["key"]

    @property
    def weight(self) -> np.ndarray | None:
        """Importance-sampling weights (prioritized streams), else None."""
        return self._arrays.get("weight")

    @property
    def prob(self) -> np.ndarray | None:
        """Each item's draw probability within its side (prioritized streams), else None."""
        return self._arrays.get("prob")

    def buffer_range(self) -> tuple[int, int]:
        """(address, bytes) of the batch in shared memory."""
        return self._b.buffer_range()

    def split(self) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
        """(offline items, online items), each a dict of views."""
        n = self.offline
        return {k: v[:n] for k, v in self._arrays.items()}, {k: v[n:] for k, v in self._arrays.items()}

    def copy(self) -> dict[str, np.ndarray]:
        """Every array copied out of shared memory."""
        return {k: v.copy() for k, v in self._arrays.items()}


@_one_thread
class Stream(Iterator):
    """Mixed batches of one experiment, sampled by the daemon ahead of use
    (``prefetch`` in flight). Items are N-step transitions (``n``,
    ``gamma``) or, with ``sequence=L``, sequences of L steps;
    ``frame_stack={"camera": 3}`` stacks observation frames.

    ``selector`` picks items on both sides (``"uniform"``, ``"prioritized"``
    for PER with α 0.6 and β 0.4, ``"prioritized:alpha=0.7,beta=0.5,beta_final=1,beta_batches=100000"``,
    or ``"fifo"``/``"lifo"`` on the online ring); ``offline_selector`` and
    ``online_selector`` set one side. With a prioritized side, batches carry
    ``weight`` and ``prob``, and ``update_priorities`` sends new priorities;
    ``save_priorities(path)`` writes them and ``priorities=path`` restores
    them (a damaged or foreign file refuses the stream).

    Held batches stay in the daemon's shared memory: a stream lends
    ``2 * (prefetch + 1) * held`` at once (``held`` 2 by default, at most
    64; with ``prefetch=2``, 12) to a learner that holds them in the order
    received, fewer when those it keeps came through the same one of its
    ``2 * (prefetch + 1)`` request slots; past that, ``next()`` raises
    ``RaedError`` saying so. Keep copies (``batch.copy()``) of batches kept
    for long."""

    def __init__(
        self,
        client: Client,
        experiment: str,
        *,
        batch_size: int = 256,
        n: int = 5,
        gamma: float = 0.99,
        sequence: int | None = None,
        frame_stack: Mapping[str, int] | None = None,
        seed: int = 0,
        prefetch: int = 2,
        held: int | None = None,
        timeout: float = 30.0,
        selector: str | None = None,
        offline_selector: str | None = None,
        online_selector: str | None = None,
        priorities: str | os.PathLike | None = None,
    ):
        kind = {"kind": "sequence", "len": int(sequence)} if sequence else {"kind": "n_step", "n": int(n), "gamma": float(gamma)}
        item = {"kind": kind, "frame_stack": [[f, int(k)] for f, k in (frame_stack or {}).items()]}
        sampler: dict[str, Any] = {"batch_size": int(batch_size), "item": item, "seed": int(seed)}
        selectors = {}
        if selector is not None:
            both = json.loads(_raed.parse_selector(selector))
            selectors = {"offline": both if both["kind"] not in ("fifo", "lifo") else {"kind": "uniform"}, "online": both}
        if offline_selector is not None:
            selectors["offline"] = json.loads(_raed.parse_selector(offline_selector))
        if online_selector is not None:
            selectors["online"] = json.loads(_raed.parse_selector(online_selector))
        if selectors:
            sampler["selectors"] = selectors
        spec = {"experiment": experiment, "sampler": sampler, "prefetch": int(prefetch)}
        if held is not None:
            spec["held"] = int(held)
        if priorities is not None:
            spec["priorities"] = os.path.abspath(priorities)
        _mine(client)
        self._client = client
        self.experiment = experiment
        self._s = _raed.Stream(client._c, json.dumps(spec), float(timeout))
        self.info = json.loads(self._s.info())

    @property
    def archives(self) -> list[str]:
        """Offline archives' ids: ``source`` k+1 is ``archives[k]``."""
        return list(self.info.get("archives", []))

    def next(self) -> Batch:
        """The next batch; raises ``StreamClosedError`` when the stream ends."""
        return Batch(self._s.next())

    def update_priorities(self, source: Any, key: Any, priority: Any) -> None:
        """New priorities (e.g. |TD error|) for items of batches received,
        named by their ``source`` and ``key`` (a batch's arrays; numpy
        arrays, torch tensors or sequences). Never blocks: they go with the
        next batch request, and the daemon applies them before it plans
        that batch. Keys the stream no longer holds are dropped and counted
        (``raed status``)."""
        def arr(x: Any, dt: Any) -> np.ndarray:
            if hasattr(x, "detach"):
                x = x.detach().cpu().numpy()
            return np.ascontiguousarray(x, dtype=dt).reshape(-1)

        self._s.update_priorities(arr(source, np.int32), arr(key, np.int64), arr(priority, np.float32))

    def save_priorities(self, path: str | os.PathLike) -> int:
        """Writes the stream's priority state (the daemon does, atomically,
        owner-only); returns its bytes. ``c.stream(..., priorities=path)``
        restores it onto a stream of the same selection. Updates still
        waiting for a request are not in it."""
        return self._client.call("save_priorities", stream=self.info["id"], path=os.path.abspath(path))["bytes"]

    @property
    def pending_updates(self) -> int:
        """Priority updates waiting for the next request."""
        return self._s.pending_updates()

    def __next__(self) -> Batch:
        try:
            return Batch(self._s.next())
        except _raed.StreamClosedError:
            raise StopIteration from None

    def close(self) -> None:
        self._s.close()

    def __enter__(self) -> Stream:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


@_one_thread
class ParamsPublisher:
    """Publishes policy parameters (bytes, with a version) to an
    experiment's actors; they read the newest."""

    def __init__(self, root: str | os.PathLike, experiment: str):
        self._p = _raed.ParamsWriter(str(root), experiment)

    def publish(self, version: int, data: bytes) -> None:
        self._p.publish(int(version), bytes(data))

    def refresh(self) -> None:
        """Hands the newest parameters to readers that joined since (cheap)."""
        self._p.refresh()


@_one_thread
class ParamsReader:
    """Reads the newest parameters of an experiment without blocking."""

    def __init__(self, root: str | os.PathLike, experiment: str):
        self._r = _raed.ParamsListener(str(root), experiment)

    def latest(self) -> tuple[int, bytes] | None:
        """(version, bytes) published since the last call, or None."""
        return self._r.latest()

    @property
    def version(self) -> int | None:
        return self._r.version


class Archive:
    """An archive opened read-only by memory map: ``column(name)`` is a
    numpy view ``[steps, *shape]`` of the file."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self._a = _raed.ArchiveReader(str(self.path))
        self.schema = Schema(json.loads(self._a.schema()))
        self.meta = json.loads(self._a.meta())

    @staticmethod
    def find(root: str | os.PathLike, id_or_name: str) -> Archive:
        """By id, unique id prefix or experiment name (the newest of that name)."""
        base = Path(root) / "archives"
        dirs = sorted(p for p in base.iterdir() if p.is_dir()) if base.is_dir() else []
        exact = [p for p in dirs if p.name == id_or_name]
        if exact:
            return Archive(exact[0])
        prefixed = [p for p in dirs if p.name.startswith(id_or_name)]
        if len(prefixed) == 1:
            return Archive(prefixed[0])
        named = []
        for p in dirs:
            try:
                a = Archive(p)
            except _raed.ArchiveError:
                continue
            if a.meta.get("experiment", {}).get("name") == id_or_name:
                named.append(a)
        if named:
            return max(named, key=lambda a: a.meta.get("created_us", 0))
        raise _raed.ArchiveError(f"no archive {id_or_name!r} in {base}")

    @property
    def id(self) -> str:
        return self._a.id

    @property
    def steps(self) -> int:
        return self._a.steps

    @property
    def sealed(self) -> bool:
        return self._a.sealed

    def column(self, name: str) -> np.ndarray:
        return self._a.column(name)

    def episodes(self) -> list[dict[str, Any]]:
        """Committed episodes in archive order: position, first_step,
        length (final observation included), terminal, return."""
        return [dict(position=p, first_step=f, length=n, terminal=t, episode_return=r) for p, f, n, t, r in self._a.episodes()]
