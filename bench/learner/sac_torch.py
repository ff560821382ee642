"""The SAC update of raed-learner (learner/src/sac.rs) in PyTorch, for the
speed comparison: twin critics with Polyak targets (tau 0.005), a
tanh-Gaussian policy (log-std clamped to [-20, 2]), a learned temperature
towards -|A|, Adam at 3e-4, the same sizes, batch and thread count. Batches
are random tensors prepared before timing (as the Rust side does), so both
time the update alone.

With --pixels WxH, learner/src/encoder.rs's IMPALA encoder (stages of a 3x3
conv, a 3x3 max pool with stride 2 and padding 1, residual blocks
x + conv(relu(conv(relu(x)))); blocks 2,2,2, channels 16/32/32; ReLU,
flatten, linear to 256, ReLU) in front of the critics, trained by their
loss, its Polyak copy in the target; the policy reads its features (the
state after them) detached, and the next observations' features of the
online encoder without a graph; as sac.rs does.

    python sac_torch.py --obs 5 --act 1 --batch 256 --hidden 256,256 \
        --threads 1 --updates 300 --warmup 20 --reps 3 [--pixels 64x64] [--device cuda]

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


class Res(nn.Module):
    def __init__(self, c):
        super().__init__()
        self.c1, self.c2 = nn.Conv2d(c, c, 3, padding=1), nn.Conv2d(c, c, 3, padding=1)

    def forward(self, x):
        return x + self.c2(F.relu(self.c1(F.relu(x))))


class Impala(nn.Module):
    def __init__(self, h, w, channels=(16, 32, 32), blocks=(2, 2, 2), features=256):
        super().__init__()
        layers, cin = [], 3
        for c, nb in zip(channels, blocks):
            layers += [nn.Conv2d(cin, c, 3, padding=1), nn.MaxPool2d(3, stride=2, padding=1)]
            layers += [Res(c) for _ in range(nb)]
            cin, h, w = c, (h + 1) // 2, (w + 1) // 2
        self.body = nn.Sequential(*layers)
        self.linear = nn.Linear(cin * h * w, features)

    def forward(self, x):
        return F.relu(self.linear(F.relu(self.body(x)).flatten(1)))


class Torso(nn.Module):
    """[encoder features, state], or the state alone."""
    def __init__(self, encoder):
        super().__init__()
        self.encoder = encoder

    def forward(self, state, pixels):
        return state if self.encoder is None else torch.cat([self.encoder(pixels), state], 1)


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
    p.add_argument("--pixels", default="")
    p.add_argument("--device", default="cpu", help="cpu, or cuda[:N] with a CUDA build of torch")
    o = p.parse_args()
    torch.set_num_threads(o.threads)
    # Every module and tensor below is made on the device; each update
    # reads the temperature back (.item()), which waits for the GPU.
    torch.set_default_device(o.device)
    torch.manual_seed(0)
    h = [int(x) for x in o.hidden.split(",")]
    d, a, b = o.obs, o.act, o.batch
    frame = tuple(int(v) for v in o.pixels.split("x"))[::-1] if o.pixels else None  # (H, W)
    torso = Torso(Impala(*frame) if frame else None)
    target_torso = Torso(Impala(*frame) if frame else None)
    target_torso.load_state_dict(torso.state_dict())
    f = d + (256 if frame else 0)
    policy = mlp([f] + h + [2 * a])
    q1, q2 = mlp([f + a] + h + [1]), mlp([f + a] + h + [1])
    t1, t2 = mlp([f + a] + h + [1]), mlp([f + a] + h + [1])
    t1.load_state_dict(q1.state_dict()); t2.load_state_dict(q2.state_dict())
    log_alpha = torch.zeros(1, requires_grad=True)
    opt_p = torch.optim.Adam(policy.parameters(), lr=3e-4)
    opt_q = torch.optim.Adam(list(torso.parameters()) + list(q1.parameters()) + list(q2.parameters()), lr=3e-4)
    opt_a = torch.optim.Adam([log_alpha], lr=3e-4)
    target_entropy = -float(a)
    px = lambda: torch.rand(b, 3, *frame) if frame else None
    batches = [dict(obs=torch.randn(b, d), next_obs=torch.randn(b, d), action=torch.rand(b, a) * 2 - 1,
                    reward=torch.randn(b), discount=torch.full((b,), 0.95), pixels=px(), next_pixels=px())
               for _ in range(8)]

    def update(x):
        alpha = log_alpha.exp().item()
        with torch.no_grad():
            next_in = torso(x["next_obs"], x["next_pixels"]) if frame else x["next_obs"]
            an, lpn = sample(policy(next_in), a)
            z = torch.cat([target_torso(x["next_obs"], x["next_pixels"]), an], 1)
            y = x["reward"] + x["discount"] * (torch.min(t1(z), t2(z)).squeeze(1) - alpha * lpn)
        feats = torso(x["obs"], x["pixels"])
        z = torch.cat([feats, x["action"]], 1)
        loss_q = (q1(z).squeeze(1) - y).pow(2).mean() + (q2(z).squeeze(1) - y).pow(2).mean()
        opt_q.zero_grad(set_to_none=True); loss_q.backward(); opt_q.step()
        feats = feats.detach()
        an, lp = sample(policy(feats), a)
        for q in (q1, q2):
            q.requires_grad_(False)
        z = torch.cat([feats, an], 1)
        loss_p = (alpha * lp - torch.min(q1(z), q2(z)).squeeze(1)).mean()
        opt_p.zero_grad(set_to_none=True); loss_p.backward(); opt_p.step()
        for q in (q1, q2):
            q.requires_grad_(True)
        loss_a = -(log_alpha * (lp.detach() + target_entropy)).mean()
        opt_a.zero_grad(set_to_none=True); loss_a.backward(); opt_a.step()
        with torch.no_grad():
            for t, q in ((t1, q1), (t2, q2), (target_torso, torso)):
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
    print(json.dumps({"impl": "pytorch", "torch": torch.__version__, "threads": o.threads, "device": o.device, "batch": b,
                      "obs": d, "act": a, "hidden": h, "pixels": o.pixels, "updates_per_s": rates, "median": statistics.median(rates)}))


if __name__ == "__main__":
    main()
