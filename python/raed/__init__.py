"""raed from Python: the daemon's control service, actors' writers,
learners' zero-copy batch streams and the params channel, through the same
Rust client the Rust actors and learners link (``raed._raed``).

    import raed
    c = raed.connect()                       # the CLI's default root
    c.create_experiment("run-2", "obs:f32[3];action:f32[1]", offline="lineage:run-1", ratio="1/2")
    with c.writer("run-2") as w:             # an actor
        w.append(obs=o, action=a, reward=r, discount=1.0)
        ...
        w.append(obs=final)
        w.end_episode(terminal=True)
    for batch in c.stream("run-2", batch_size=256, n=5, gamma=0.99):
        obs = batch["obs/obs"]               # read-only numpy view of shared memory
"""

from ._raed import (
    ArchiveError,
    DaemonGoneError,
    NoBatchError,
    NoDaemonError,
    RaedError,
    RaedPermissionError,
    RaedTimeoutError,
    RefusedError,
    StreamClosedError,
)
from .core import (
    Archive,
    Batch,
    Client,
    ParamsPublisher,
    ParamsReader,
    Schema,
    Step,
    Stream,
    Writer,
    connect,
    dtype_name,
    schema_text,
)


def default_root():
    """The data root the CLI uses when no ``--root`` is given."""
    from pathlib import Path

    from . import _raed

    return Path(_raed.default_root())


__all__ = [
    "Archive",
    "ArchiveError",
    "Batch",
    "Client",
    "DaemonGoneError",
    "NoBatchError",
    "NoDaemonError",
    "ParamsPublisher",
    "ParamsReader",
    "RaedError",
    "RaedPermissionError",
    "RaedTimeoutError",
    "RefusedError",
    "Schema",
    "Step",
    "Stream",
    "StreamClosedError",
    "Writer",
    "connect",
    "default_root",
    "dtype_name",
    "schema_text",
]
