"""A TorchRL SAC training loop whose replay buffer is a raed stream.

The loop is TorchRL's own (SACLoss, SoftUpdate, Adam); only the data path
changes. Before:

    rb = ReplayBuffer(storage=LazyTensorStorage(100_000), batch_size=256)
    for data in collector:
        rb.extend(data)
        batch = rb.sample()
        ...

After (actors publish to the daemon instead of rb.extend; here a Gymnasium
Pendulum published by raed.gym.Publish in this process):

    stream = client.stream("pendulum", batch_size=256, n=1, gamma=1.0)
    batch = raed.torchrl.sample(stream)

    python examples/torchrl_swap.py --root ~/rae --updates 2000
(needs a running `raed start --root ~/rae`; --ratio with --offline
replays earlier experiments' archives, RaE.)
"""

import argparse

import gymnasium
import numpy as np
import torch
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import SACLoss, SoftUpdate

import raed
import raed.gym
import raed.torchrl


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("--root", default=None)
    p.add_argument("--experiment", default="pendulum")
    p.add_argument("--offline", default=None, help="e.g. names:pendulum-1 (RaE)")
    p.add_argument("--ratio", default="1/2")
    p.add_argument("--updates", type=int, default=2000)
    p.add_argument("--warmup", type=int, default=1000)
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    torch.manual_seed(a.seed)
    client = raed.connect(a.root)
    opts = {"offline": a.offline, "ratio": a.ratio} if a.offline else {}
    env = raed.gym.Publish(gymnasium.make("Pendulum-v1"), client, a.experiment, create=True, **opts)
    obs, _ = env.reset(seed=a.seed)

    actor_net = nn.Sequential(MLP(in_features=3, out_features=2, num_cells=[64, 64]), NormalParamExtractor())
    actor = ProbabilisticActor(
        TensorDictModule(actor_net, in_keys=["observation"], out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"],
        distribution_class=TanhNormal,
        distribution_kwargs={"low": -2.0, "high": 2.0},
        return_log_prob=True,
    )
    qvalue = ValueOperator(MLP(in_features=4, out_features=1, num_cells=[64, 64]), in_keys=["observation", "action"])
    loss_module = SACLoss(actor, qvalue, num_qvalue_nets=2, target_entropy=-1.0)
    loss_module.make_value_estimator(gamma=0.99)
    target = SoftUpdate(loss_module, tau=0.005)
    optim = torch.optim.Adam(loss_module.parameters(), lr=3e-4)

    stream = None
    losses = []
    rng = np.random.default_rng(a.seed)
    for step in range(a.warmup + a.updates):
        # Act (the collector's part): random during warm-up, then the policy.
        if step < a.warmup:
            action = rng.uniform(-2, 2, size=(1,)).astype(np.float32)
        else:
            with torch.no_grad():
                td = actor(raed.torchrl.TensorDict({"observation": torch.as_tensor(obs)[None]}, batch_size=[1]))
                action = td["action"][0].numpy()
        obs, _, term, trunc, _ = env.step(action)
        if term or trunc:
            obs, _ = env.reset()
        if step < a.warmup:
            continue
        if stream is None:
            env.writer.flush()
            stream = client.stream(a.experiment, batch_size=256, n=1, gamma=1.0, seed=a.seed)
        # Learn: raed's batch in TorchRL's layout, TorchRL's loss.
        batch = raed.torchrl.sample(stream)
        loss_vals = loss_module(batch)
        loss = loss_vals["loss_actor"] + loss_vals["loss_qvalue"] + loss_vals["loss_alpha"]
        optim.zero_grad()
        loss.backward()
        optim.step()
        target.step()
        losses.append(float(loss_vals["loss_qvalue"].detach()))
    env.close()
    stream.close()
    print(f"updates {a.updates}: critic loss first 100 {np.mean(losses[:100]):.3f}, last 100 {np.mean(losses[-100:]):.3f}")
    return losses


if __name__ == "__main__":
    main()
