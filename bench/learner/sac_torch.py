"""The SAC update of raed-learner (learner/src/sac.rs) in PyTorch, for the
speed comparison: twin critics with Polyak targets (tau 0.005), a
tanh-Gaussian policy (log-std clamped to [-20, 2]), a learned temperature
towards -|A|, Adam at 3e-4, the same sizes, batch and thread count. Batches
are random tensors prepared before timing (as the Rust side does), so both
time the update alone.

    python sac_torch.py --obs 5 --act 1 --batch 256 --hidden 256,256 \
        --threads 1 --updates 300 --warmup 20 --reps 3

Prints one JSON line: updates/s per repetition and the median.
"""
import argparse, json, math, statistics, time

import torch
import torch.nn as nn
import torch.nn.functional as F


def mlp(sizes):
    layers = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i + 2 < len(sizes):
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


def sample(out, a):
    mean, log_std = out[:, :a], out[:, a:].clamp(-20.0, 2.0)
    eps = torch.randn_like(mean)
    u = mean + log_std.exp() * eps
    gauss = (-0.5 * eps.pow(2) - log_std).sum(1) - a * 0.5 * math.log(2 * math.pi)
    corr = (2.0 * (math.log(2.0) - u - F.softplus(-2.0 * u))).sum(1)
    return torch.tanh(u), gauss - corr


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--obs", type=int, default=5)
    p.add_argument("--act", type=int, default=1)
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--hidden", default="256,256")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--updates", type=int, default=300)
    p.add_argument("--warmup", type=int, default=20)
    p.add_argument("--reps", type=int, default=3)
    o = p.parse_args()
    torch.set_num_threads(o.threads)
    torch.manual_seed(0)
    h = [int(x) for x in o.hidden.split(",")]
    d, a, b = o.obs, o.act, o.batch
    policy = mlp([d] + h + [2 * a])
    q1, q2 = mlp([d + a] + h + [1]), mlp([d + a] + h + [1])
    t1, t2 = mlp([d + a] + h + [1]), mlp([d + a] + h + [1])
    t1.load_state_dict(q1.state_dict()); t2.load_state_dict(q2.state_dict())
    log_alpha = torch.zeros(1, requires_grad=True)
    opt_p = torch.optim.Adam(policy.parameters(), lr=3e-4)
    opt_q = torch.optim.Adam(list(q1.parameters()) + list(q2.parameters()), lr=3e-4)
    opt_a = torch.optim.Adam([log_alpha], lr=3e-4)
    target_entropy = -float(a)
    batches = [dict(obs=torch.randn(b, d), next_obs=torch.randn(b, d), action=torch.rand(b, a) * 2 - 1,
                    reward=torch.randn(b), discount=torch.full((b,), 0.95)) for _ in range(8)]

    def update(x):
        alpha = log_alpha.exp().item()
        with torch.no_grad():
            an, lpn = sample(policy(x["next_obs"]), a)
            z = torch.cat([x["next_obs"], an], 1)
            y = x["reward"] + x["discount"] * (torch.min(t1(z), t2(z)).squeeze(1) - alpha * lpn)
        z = torch.cat([x["obs"], x["action"]], 1)
        loss_q = (q1(z).squeeze(1) - y).pow(2).mean() + (q2(z).squeeze(1) - y).pow(2).mean()
        opt_q.zero_grad(set_to_none=True); loss_q.backward(); opt_q.step()
        an, lp = sample(policy(x["obs"]), a)
        for q in (q1, q2):
            q.requires_grad_(False)
        z = torch.cat([x["obs"], an], 1)
        loss_p = (alpha * lp - torch.min(q1(z), q2(z)).squeeze(1)).mean()
        opt_p.zero_grad(set_to_none=True); loss_p.backward(); opt_p.step()
        for q in (q1, q2):
            q.requires_grad_(True)
        loss_a = -(log_alpha * (lp.detach() + target_entropy)).mean()
        opt_a.zero_grad(set_to_none=True); loss_a.backward(); opt_a.step()
        with torch.no_grad():
            for t, q in ((t1, q1), (t2, q2)):
                for pt, pq in zip(t.parameters(), q.parameters()):
                    pt.mul_(0.995).add_(pq, alpha=0.005)

    for i in range(o.warmup):
        update(batches[i % 8])
    rates = []
    for _ in range(o.reps):
        t = time.perf_counter()
        for i in range(o.updates):
            update(batches[i % 8])
        rates.append(o.updates / (time.perf_counter() - t))
    print(json.dumps({"impl": "pytorch", "torch": torch.__version__, "threads": o.threads, "batch": b,
                      "obs": d, "act": a, "hidden": h, "updates_per_s": rates, "median": statistics.median(rates)}))


if __name__ == "__main__":
    main()
