"""A PyTorch SAC learner fed by Rust `rae-actor` processes through the raed
daemon, publishing its policy back to them.

    python examples/sac.py --root ~/rae --bin target/release \
        --task cartpole.swingup --steps 100000 --seed 0 --out runs/sac-0
    python examples/sac.py ... --offline names:sac-0 --ratio 1/2     # RaE

The daemon must run on --root (`raed start --root ~/rae`). The script
creates the experiment (the task's schema from `rae-actor --print-schema`,
one update per environment step: samples per insert = the batch size,
within 64 batches),
starts --actors `rae-actor --policy params` processes, trains SAC on the
mixed 5-step batches (twin critics, Polyak 0.005, a tanh-Gaussian policy,
a learned temperature towards -|A|, Adam 3e-4, 256-256 ReLU networks,
batch 256, gamma 0.99: the same agent as learner/src/sac.rs), publishes the
policy to the actors every --publish-every updates in the actors' portable
format (raed.policy.export_mlp, head tanh_gaussian), and records the
actors' evaluation episodes (the deterministic policy, 5 every 5 training
episodes) in OUT/metrics.jsonl. Control Suite actions lie in [-1, 1], the
policy's range.
"""

import argparse
import json
import math
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

import raed
from raed.policy import export_mlp


def mlp(sizes):
    layers = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i + 2 < len(sizes):
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


class SAC:
    def __init__(self, obs_dim, act_dim, hidden=(256, 256), lr=3e-4, tau=0.005):
        self.policy = mlp([obs_dim, *hidden, 2 * act_dim])
        self.q = nn.ModuleList([mlp([obs_dim + act_dim, *hidden, 1]) for _ in range(2)])
        self.q_target = nn.ModuleList([mlp([obs_dim + act_dim, *hidden, 1]) for _ in range(2)])
        self.q_target.load_state_dict(self.q.state_dict())
        self.log_alpha = torch.zeros((), requires_grad=True)
        self.target_entropy = -float(act_dim)
        self.opt_pi = torch.optim.Adam(self.policy.parameters(), lr=lr)
        self.opt_q = torch.optim.Adam(self.q.parameters(), lr=lr)
        self.opt_alpha = torch.optim.Adam([self.log_alpha], lr=lr)
        self.tau, self.act_dim = tau, act_dim

    def sample(self, obs):
        out = self.policy(obs)
        mean, log_std = out[:, : self.act_dim], out[:, self.act_dim :].clamp(-20, 2)
        std = log_std.exp()
        u = mean + std * torch.randn_like(mean)
        a = torch.tanh(u)
        logp = (-0.5 * ((u - mean) / std) ** 2 - log_std - 0.5 * math.log(2 * math.pi)).sum(1)
        logp = logp - (2 * (math.log(2) - u - F.softplus(-2 * u))).sum(1)
        return a, logp

    def update(self, obs, act, ret, disc, next_obs):
        alpha = self.log_alpha.exp().detach()
        with torch.no_grad():
            a2, logp2 = self.sample(next_obs)
            x2 = torch.cat([next_obs, a2], 1)
            v2 = torch.min(self.q_target[0](x2), self.q_target[1](x2)).squeeze(1) - alpha * logp2
            y = ret + disc * v2
        x = torch.cat([obs, act], 1)
        q_loss = sum(F.mse_loss(q(x).squeeze(1), y) for q in self.q)
        self.opt_q.zero_grad()
        q_loss.backward()
        self.opt_q.step()
        a, logp = self.sample(obs)
        xa = torch.cat([obs, a], 1)
        pi_loss = (alpha * logp - torch.min(self.q[0](xa), self.q[1](xa)).squeeze(1)).mean()
        self.opt_pi.zero_grad()
        pi_loss.backward()
        self.opt_pi.step()
        alpha_loss = -(self.log_alpha * (logp.detach() + self.target_entropy)).mean()
        self.opt_alpha.zero_grad()
        alpha_loss.backward()
        self.opt_alpha.step()
        with torch.no_grad():
            for p, pt in zip(self.q.parameters(), self.q_target.parameters()):
                pt.mul_(1 - self.tau).add_(self.tau * p)
        return float(q_loss.detach()), float(pi_loss.detach())


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--root", default=None)
    p.add_argument("--bin", default="target/release", help="directory of rae-actor")
    p.add_argument("--task", default="cartpole.swingup")
    p.add_argument("--experiment", default=None, help="default: sac-SEED (rae-sac-SEED with --offline)")
    p.add_argument("--steps", type=int, default=100_000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--actors", type=int, default=1)
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--warmup", type=int, default=1000, help="steps in the ring before the first update")
    p.add_argument("--publish-every", type=int, default=250)
    p.add_argument("--offline", default=None, help="RaE: replay these archives (e.g. names:sac-0)")
    p.add_argument("--ratio", default="1/2")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", default=None)
    a = p.parse_args(argv)
    torch.manual_seed(a.seed)
    torch.set_num_threads(a.threads)
    name = a.experiment or (f"rae-sac-{a.seed}" if a.offline else f"sac-{a.seed}")
    out = Path(a.out or f"runs/{name}")
    out.mkdir(parents=True, exist_ok=True)
    actor_bin = str(Path(a.bin) / "rae-actor")
    schema = subprocess.run([actor_bin, "--task", a.task, "--print-schema"], check=True, capture_output=True, text=True).stdout.strip()
    client = raed.connect(a.root)
    opts = {"offline": a.offline, "ratio": a.ratio} if a.offline else {}
    client.create_experiment(name, schema, task=a.task, algorithm="sac-torch", seed=a.seed, tags=["python"], ring_capacity=a.steps + 10_000,
                             min_size=a.warmup, samples_per_insert=float(a.batch), error_buffer=float(64 * a.batch), **opts)
    fields = [n for n in raed.Schema(schema).observations]
    obs_dim = sum(int(np.prod(s)) for _, s in raed.Schema(schema).observations.values())
    act_dim = int(np.prod(raed.Schema(schema).action[1]))
    agent = SAC(obs_dim, act_dim)
    publisher = client.params_publisher(name)
    version = 1
    publisher.publish(version, export_mlp(agent.policy, fields, head="tanh_gaussian"))

    metrics = open(out / "metrics.jsonl", "w")
    lock = threading.Lock()
    per_actor = max(1, a.steps // a.actors)

    def follow(proc, k):
        done_train = 0
        for line in proc.stdout:
            try:
                ev = json.loads(line)
            except json.JSONDecodeError:
                continue
            if ev.get("event") != "episode":
                continue
            if not ev["eval"]:
                done_train += ev["steps"]
                continue
            with lock:
                metrics.write(json.dumps({"actor": k, "env_steps_of_actor": done_train, "eval_return": ev["return"], "policy_version": ev["policy_version"]}) + "\n")
                metrics.flush()

    actors = []
    for k in range(a.actors):
        proc = subprocess.Popen(
            [actor_bin, "--root", str(client.root), "-x", name, "--task", a.task, "--seed", str(a.seed * 100 + k), "--policy", "params",
             "--steps", str(per_actor), "--eval-every", "5", "--eval-episodes", "5", "--refresh-steps", "100", "--wait-params", "30"],
            stdout=subprocess.PIPE, text=True)
        threading.Thread(target=follow, args=(proc, k), daemon=True).start()
        actors.append(proc)

    # Readers that join after a publish get it at the publisher's next
    # refresh: hand the actors the first policy while they connect.
    deadline = time.time() + 60
    while not stream_env(client, name) and time.time() < deadline and any(p.poll() is None for p in actors):
        publisher.refresh()
        time.sleep(0.01)
    stream = client.stream(name, batch_size=a.batch, n=5, gamma=0.99, seed=a.seed, prefetch=2, timeout=120)
    t0, updates = time.time(), 0
    try:
        while True:
            try:
                b = stream.next()
            except raed.NoBatchError:
                if all(p.poll() is not None for p in actors):
                    break
                continue
            except raed.StreamClosedError:
                break
            obs = torch.from_numpy(np.concatenate([b[f"obs/{f}"].reshape(a.batch, -1) for f in fields], 1))
            nxt = torch.from_numpy(np.concatenate([b[f"next_obs/{f}"].reshape(a.batch, -1) for f in fields], 1))
            act = torch.from_numpy(b["action"].reshape(a.batch, -1).copy())
            ret, disc = torch.from_numpy(b["reward"].copy()), torch.from_numpy(b["discount"].copy())
            del b
            q_loss, pi_loss = agent.update(obs, act, ret, disc, nxt)
            updates += 1
            if updates % a.publish_every == 0:
                version += 1
                publisher.publish(version, export_mlp(agent.policy, fields, head="tanh_gaussian"))
            if updates % 100 == 0:
                publisher.refresh()
            if updates % 5000 == 0:
                with lock:
                    metrics.write(json.dumps({"updates": updates, "env_steps": b_env if (b_env := stream_env(client, name)) else None, "q_loss": q_loss, "pi_loss": pi_loss, "seconds": time.time() - t0}) + "\n")
                    metrics.flush()
            if all(p.poll() is not None for p in actors):
                break
    finally:
        for proc in actors:
            proc.wait()
        stream.close()
        client.close_experiment(name)
    torch.save(agent.policy.state_dict(), out / "policy.pt")
    (out / "policy.raedmlp").write_bytes(export_mlp(agent.policy, fields, head="tanh_gaussian"))
    evals = [json.loads(l) for l in open(out / "metrics.jsonl") if "eval_return" in l]
    best = max((e["eval_return"] for e in evals), default=float("nan"))
    print(json.dumps({"experiment": name, "updates": updates, "seconds": time.time() - t0, "evaluations": len(evals), "best_eval_return": best}))


def stream_env(client, name):
    for e in client.experiments():
        if e.get("name") == name:
            return e.get("steps_ingested")
    return None


if __name__ == "__main__":
    sys.exit(main())
