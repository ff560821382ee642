"""Fixtures: a real daemon (`raed start`) on a temporary data root.

The binaries are the workspace's: `$RAED_BIN_DIR` (scripts/test.sh sets it
to the build directory of `cargo test`), else `$CARGO_TARGET_DIR/debug`,
else `target/debug`.
"""

import os
import shutil
import signal
import subprocess
import tempfile
import time
from pathlib import Path

import pytest

import raed

REPO = Path(__file__).resolve().parents[2]


def bin_dir() -> Path:
    if os.environ.get("RAED_BIN_DIR"):
        return Path(os.environ["RAED_BIN_DIR"])
    target = Path(os.environ.get("CARGO_TARGET_DIR", REPO / "target"))
    return target / "debug"


def binary(name: str) -> str:
    p = bin_dir() / name
    if not p.exists():
        pytest.fail(f"{p} is missing: build the workspace first (cargo build --workspace), or set RAED_BIN_DIR")
    return str(p)


class Daemon:
    def __init__(self, root: Path, *flags: str):
        self.root = root
        self.log = root / "daemon.log"
        self.proc = subprocess.Popen(
            [binary("raed"), "start", "--root", str(root), "--sync", "false", "--liveness-ms", "50", *flags],
            stderr=open(self.log, "ab"),
            stdout=subprocess.DEVNULL,
        )
        deadline = time.monotonic() + 60
        while True:
            if self.proc.poll() is not None:
                raise RuntimeError(f"the daemon exited with {self.proc.returncode}: {self.log.read_text()}")
            try:
                if raed.connect(root).status()["daemon"]["pid"] == self.proc.pid:
                    break
            except raed.RaedError:
                pass
            if time.monotonic() > deadline:
                raise RuntimeError("the daemon did not come up")
            time.sleep(0.02)

    def client(self) -> raed.Client:
        return raed.connect(self.root)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(60)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()

    def kill(self) -> None:
        self.proc.kill()
        self.proc.wait()


@pytest.fixture
def root():
    d = Path(tempfile.mkdtemp(prefix="raed-py-"))
    yield d
    # The root's files in /dev/shm: a daemon's clean stop leaves them while
    # a client of the test is alive, and a killed daemon always does.
    key = d / "ipc.key"
    if key.exists():
        shutil.rmtree(Path("/dev/shm") / f"raed-{key.read_text().strip()}", ignore_errors=True)
    shutil.rmtree(d, ignore_errors=True)


@pytest.fixture
def daemon(root):
    d = Daemon(root)
    yield d
    d.stop()
