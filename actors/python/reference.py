#!/usr/bin/env python3
"""Reference trajectories from Python dm_control, for the Rust tasks' tests.

    reference.py TASK [--seed S] [--episodes E] [--steps N] [--resets K] [--set J=V,...]

Loads `suite.load(domain, task)` with task seed S, and for each of E episodes
records, after `reset()`, the model fields tasks randomise at reset
(body_pos, body_quat, geom_pos, geom_size, wrap_prm) and the full integration state
(mj_getState, mjSTATE_INTEGRATION), then N uniform random actions (float32
values) with the observation, reward and discount after each. With K > 0 it
also records the mean, standard deviation, minimum and maximum of qpos and
qvel over K further resets (the initial-state distribution). Writes one JSON
object to stdout. Run on mujoco 3.17.0, the engine mujoco-rs links.
"""
import argparse
import json
import os
import sys

os.environ.setdefault("MUJOCO_GL", "disable")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from dm_control import suite  # noqa: E402

MODEL_FIELDS = ("body_pos", "body_quat", "geom_pos", "geom_size", "wrap_prm")


def observation(obs):
    return {k: {"shape": list(np.shape(v)), "values": np.asarray(v, dtype=np.float64).ravel().tolist()}
            for k, v in obs.items()}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("task")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--episodes", type=int, default=1)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--resets", type=int, default=0)
    ap.add_argument("--set", default="", help="JOINT=VALUE,...: positions set after each reset "
                    "(to start from states the random reset rarely reaches)")
    args = ap.parse_args()
    if mujoco.__version__ != "3.17.0":
        sys.exit(f"reference.py: mujoco {mujoco.__version__}, expected 3.17.0 (the engine mujoco-rs links)")

    domain, task = args.task.split(".", 1)
    env = suite.load(domain, task, task_kwargs={"random": args.seed})
    physics = env.physics
    model, data = physics.model.ptr, physics.data.ptr
    spec = env.action_spec()
    actions = np.random.RandomState(args.seed + 10_000)
    state_spec = mujoco.mjtState.mjSTATE_INTEGRATION
    out = {
        "task": args.task,
        "mujoco": mujoco.__version__,
        "timestep": physics.timestep(),
        "control_timestep": env.control_timestep(),
        "step_limit": env._step_limit,
        "observation_spec": {k: list(v.shape) for k, v in env.observation_spec().items()},
        # JSON objects carry no order for the Rust side (serde_json sorts keys).
        "observation_names": list(env.observation_spec().keys()),
        "action_minimum": spec.minimum.tolist(),
        "action_maximum": spec.maximum.tolist(),
        "episodes": [],
    }
    overrides = [kv.split("=") for kv in args.set.split(",") if kv]
    for _ in range(args.episodes):
        ts = env.reset()
        if overrides:
            for joint, value in overrides:
                physics.named.data.qpos[joint] = float(value)
            physics.after_reset()
            ts = ts._replace(observation=env.task.get_observation(physics))
        state = np.zeros(mujoco.mj_stateSize(model, state_spec))
        mujoco.mj_getState(model, data, state, state_spec)
        episode = {
            "model": {f: getattr(model, f).ravel().tolist() for f in MODEL_FIELDS},
            "state": state.tolist(),
            "observation": observation(ts.observation),
            "steps": [],
        }
        for _ in range(args.steps):
            a = actions.uniform(spec.minimum, spec.maximum).astype(np.float32).astype(np.float64)
            ts = env.step(a)
            episode["steps"].append({
                "action": a.tolist(),
                "reward": float(ts.reward),
                "discount": float(ts.discount),
                "last": bool(ts.last()),
                "observation": observation(ts.observation),
            })
            if ts.last():
                break
        out["episodes"].append(episode)
    if args.resets > 0:
        qpos, qvel = [], []
        for _ in range(args.resets):
            env.reset()
            qpos.append(physics.data.qpos.copy())
            qvel.append(physics.data.qvel.copy())
        out["resets"] = {}
        for name, xs in (("qpos", np.array(qpos)), ("qvel", np.array(qvel))):
            out["resets"][name] = {"mean": xs.mean(0).tolist(), "std": xs.std(0).tolist(),
                                   "min": xs.min(0).tolist(), "max": xs.max(0).tolist()}
    json.dump(out, sys.stdout)


if __name__ == "__main__":
    main()
