"""The Python client in the main job (scripts/run.sh): a Python learner
samples an experiment that Rust actors fill, then a Gymnasium actor in
Python publishes Pendulum episodes to a new experiment while the learner
samples it, and the archive is read back.

    python examples/quickstart.py --root ROOT --experiment NAME [--batches 50]
"""

import argparse
import time

import gymnasium
import numpy as np

import raed
import raed.gym


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--root", default=None)
    p.add_argument("--experiment", required=True)
    p.add_argument("--batches", type=int, default=50)
    a = p.parse_args()
    c = raed.connect(a.root)

    # A learner on the Rust actors' experiment: batches as numpy views.
    s = c.stream(a.experiment, batch_size=256, n=5, gamma=0.99)
    t = time.perf_counter()
    off = 0
    for _ in range(a.batches):
        b = s.next()
        off += b.offline
    dt = time.perf_counter() - t
    shapes = ", ".join(f"{k} {v.dtype}{list(v.shape)}" for k, v in b.items() if k.startswith("obs/"))
    print(f"{a.batches} batches of 256 from {a.experiment} in {dt:.2f} s: offline share {off / (256 * a.batches):.3f}; {shapes} (read-only: {not b['action'].flags.writeable})")
    del b
    s.close()

    # A Gymnasium actor in Python, and a learner beside it.
    name = f"pendulum-{int(time.time())}"
    env = raed.gym.Publish(gymnasium.make("Pendulum-v1"), c, name, create=True, min_size=256)
    rng = np.random.default_rng(0)
    for e in range(3):
        obs, _ = env.reset(seed=e)
        done = False
        while not done:
            obs, r, term, trunc, _ = env.step(rng.uniform(-2, 2, (1,)).astype(np.float32))
            done = term or trunc
    env.writer.sync()
    s = c.stream(name, batch_size=64, n=1, gamma=1.0)
    b = s.next()
    print(f"{name}: 3 Pendulum episodes from Python; a batch of {b.size}: reward mean {float(b['reward'].mean()):.2f}, env steps {b.env_steps}")
    del b
    s.close()
    env.close()
    c.close_experiment(name)
    arch = c.archive(name)
    print(f"{name}: archive {arch.id}: {arch.steps} steps, {len(arch.episodes())} episodes, sealed {arch.sealed}")


if __name__ == "__main__":
    main()
