"""The policy exporter: a Rust rae-actor acting with an exported policy
takes the actions the Python policy computes, within 1e-5."""

import subprocess

import numpy as np
import pytest

import raed
from raed.policy import export_mlp

from conftest import binary

FIELDS = ["position", "velocity"]


def act_with(daemon, blob, name, tmp_path):
    path = tmp_path / f"{name}.policy"
    path.write_bytes(blob)
    r = subprocess.run(
        [binary("rae-actor"), "--root", str(daemon.root), "-x", name, "--task", "cartpole.balance", "--create", "--policy", str(path), "--episodes", "2", "--time-limit", "1", "--seed", "3", "-q"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    c = daemon.client()
    c.close_experiment(name)
    a = c.archive(name)
    keep = np.ones(a.steps, bool)
    for e in a.episodes():
        keep[e["first_step"] + e["length"] - 1] = False  # final steps carry no action
    x = np.concatenate([a.column("position"), a.column("velocity")], axis=1)[keep]
    return x, a.column("action")[keep]


def numpy_forward(layers, x):
    acts = {"linear": lambda v: v, "relu": lambda v: np.maximum(v, 0), "tanh": np.tanh, "elu": lambda v: np.where(v > 0, v, np.expm1(v))}
    for w, b, act in layers:
        x = acts[act](x @ np.asarray(w, np.float64).T + b)
    return x


def test_numpy_layers_export_and_a_rust_actor_agrees(daemon, tmp_path):
    rng = np.random.default_rng(1)
    layers = [(rng.normal(0, 0.5, (16, 5)), rng.normal(0, 0.1, 16), "elu"), (rng.normal(0, 0.5, (1, 16)), rng.normal(0, 0.1, 1), "linear")]
    x, actions = act_with(daemon, export_mlp(layers, FIELDS, head="tanh"), "np-policy", tmp_path)
    layers32 = [(np.float32(w), np.float32(b), a) for w, b, a in layers]
    want = np.tanh(numpy_forward(layers32, x.astype(np.float64)))
    assert len(x) > 150
    np.testing.assert_allclose(actions, want, atol=1e-5, rtol=0)


def test_a_pytorch_mlp_policy_drives_rust_actors(daemon, tmp_path):
    torch = pytest.importorskip("torch", reason="PyTorch is installed by scripts/setup.sh --test")
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(5, 32), torch.nn.Tanh(), torch.nn.Linear(32, 32), torch.nn.ReLU(), torch.nn.Linear(32, 1))
    x, actions = act_with(daemon, export_mlp(net, FIELDS, head="tanh"), "torch-policy", tmp_path)
    with torch.no_grad():
        want = torch.tanh(net(torch.from_numpy(x))).numpy()
    assert len(x) > 150
    np.testing.assert_allclose(actions, want, atol=1e-5, rtol=0)


def test_bad_policies_are_refused_in_python():
    with pytest.raises(ValueError, match="inputs after"):
        export_mlp([(np.ones((4, 5)), np.ones(4), "relu"), (np.ones((1, 3)), np.ones(1), "linear")], FIELDS)
    with pytest.raises(ValueError, match="activation"):
        export_mlp([(np.ones((1, 5)), np.ones(1), "gelu")], FIELDS)
    with pytest.raises(ValueError, match="finite"):
        export_mlp([(np.full((1, 5), np.nan), np.ones(1), "linear")], FIELDS)
    with pytest.raises(ValueError, match="head"):
        export_mlp([(np.ones((1, 5)), np.ones(1), "linear")], FIELDS, head="softmax")
    torch = pytest.importorskip("torch")
    with pytest.raises(ValueError, match="Conv"):
        export_mlp(torch.nn.Sequential(torch.nn.Conv2d(3, 3, 3)), FIELDS)


def test_a_policy_file_the_actor_cannot_use_is_refused_with_its_reason(daemon, tmp_path):
    blob = export_mlp([(np.ones((1, 4)), np.ones(1), "linear")], FIELDS)  # 4 inputs, the task has 5
    path = tmp_path / "bad.policy"
    path.write_bytes(blob)
    r = subprocess.run([binary("rae-actor"), "--root", str(daemon.root), "-x", "bad", "--task", "cartpole.balance", "--create", "--policy", str(path), "--episodes", "1", "-q"], capture_output=True, text=True, timeout=120)
    assert r.returncode != 0 and "first layer takes 4" in r.stderr, r.stderr


def test_params_channel_from_python_to_python_and_to_rust_actors(daemon, tmp_path):
    c = daemon.client()
    c.create_experiment("pp", "position:f32[3],velocity:f32[2];action:f32[1]")
    pub = c.params_publisher("pp")
    early = c.params_reader("pp")
    assert early.latest() is None and early.version is None
    rng = np.random.default_rng(2)
    layers = [(rng.normal(0, 0.5, (8, 5)), rng.normal(0, 0.1, 8), "relu"), (rng.normal(0, 0.5, (1, 8)), np.zeros(1), "linear")]
    blob = export_mlp(layers, FIELDS, head="tanh")
    pub.publish(1, b"old")
    pub.publish(7, blob)
    assert early.latest() == (7, blob) and early.version == 7
    assert early.latest() is None
    with pytest.raises(raed.RaedError, match="params"):
        c.params_reader("nope")
    # A Rust actor that joins later acts with the newest parameters.
    actor = subprocess.Popen(
        [binary("rae-actor"), "--root", str(daemon.root), "-x", "pp", "--task", "cartpole.balance", "--policy", "params", "--wait-params", "30", "--episodes", "1", "--time-limit", "1", "-q"],
        stderr=subprocess.PIPE,
        text=True,
    )
    import time

    deadline = time.monotonic() + 120
    while actor.poll() is None:  # the publisher hands late readers the newest on refresh
        assert time.monotonic() < deadline, "the actor did not finish within 120 s"
        pub.refresh()
        time.sleep(0.01)
    assert actor.returncode == 0, actor.stderr.read()
    c.close_experiment("pp")
    a = c.archive("pp")
    x = np.concatenate([a.column("position"), a.column("velocity")], axis=1)[:-1]
    want = np.tanh(numpy_forward([(np.float32(w), np.float32(b), f) for w, b, f in layers], x.astype(np.float64)))
    np.testing.assert_allclose(a.column("action")[:-1], want, atol=1e-5, rtol=0)
