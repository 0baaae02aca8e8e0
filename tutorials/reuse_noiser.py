"""Reuse nowwam's FlowNoiser in a policy that has nothing to do with NowWAM.

A tiny flow-matching behaviour-cloning policy for TorchRL's ``ToyVLAEnv``
(tracking mode: the goal action is written in the state). The noiser sits in
the replay buffer as a transform and noises the *action chunk*; the policy is
a 2-layer MLP that predicts the flow velocity from (state, noisy chunk, sigma)
and samples with a few Euler steps. Nothing here imports a NowWAM model.

Run: ``python tutorials/reuse_noiser.py`` (about 20 s on a 2-core CPU).
"""
from __future__ import annotations

import argparse

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.envs.custom import ToyVLAEnv

from nowwam.modules.flow import euler_sigmas
from nowwam.modules.noiser import FlowNoiser

ACTION_DIM, STATE_DIM, CHUNK = 2, 4, 4


class VelocityMLP(nn.Module):
    def __init__(self, hidden: int = 128) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(STATE_DIM + CHUNK * ACTION_DIM + 1, hidden), nn.SiLU(),
            nn.Linear(hidden, hidden), nn.SiLU(), nn.Linear(hidden, CHUNK * ACTION_DIM),
        )

    def forward(self, state, noisy_chunk, sigma):
        x = torch.cat([state, noisy_chunk.flatten(-2), sigma[..., None]], -1)
        return self.net(x).unflatten(-1, (CHUNK, ACTION_DIM))


def demonstrations(n: int, seed: int = 0) -> TensorDict:
    """Expert data: the right action is the target shown in the state."""
    g = torch.Generator().manual_seed(seed)
    target = torch.rand(n, ACTION_DIM, generator=g) - 0.5
    last_action = torch.rand(n, ACTION_DIM, generator=g) * 2 - 1
    state = torch.cat([last_action, target], -1)
    return TensorDict({"state": state, "chunk": target[:, None].expand(n, CHUNK, ACTION_DIM).clone()}, [n])


def train(steps: int, seed: int = 0) -> VelocityMLP:
    torch.manual_seed(seed)
    # The only nowwam piece: noise the action chunk with uniform sigma, in the buffer.
    noiser = FlowNoiser(in_key="chunk", namespace="flow", shift=1.0)
    rb = ReplayBuffer(storage=LazyTensorStorage(4096), batch_size=256, transform=noiser)
    rb.extend(demonstrations(4096, seed))
    net = VelocityMLP()
    opt = torch.optim.Adam(net.parameters(), lr=2e-3)
    for step in range(steps):
        batch = rb.sample()
        pred = net(batch["state"], batch["flow", "noisy"], batch["flow", "sigma"])
        loss = (pred - batch["flow", "target"]).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % 200 == 0 or step == steps - 1:
            print(f"step {step:4d}  flow loss {loss.item():.4f}")
    return net


@torch.no_grad()
def sample_chunk(net: VelocityMLP, state: torch.Tensor, num_steps: int = 8) -> torch.Tensor:
    x = torch.randn(*state.shape[:-1], CHUNK, ACTION_DIM)
    sigmas = euler_sigmas(num_steps)
    for s, s_next in zip(sigmas[:-1], sigmas[1:]):
        x = x + (s_next - s) * net(state, x, torch.full(state.shape[:-1], float(s)))
    return x


def evaluate(net: VelocityMLP, episodes: int = 64) -> float:
    env = ToyVLAEnv(action_dim=ACTION_DIM, state_dim=STATE_DIM, success_steps=2, batch_size=[episodes], seed=1)
    policy = TensorDictModule(lambda s: sample_chunk(net, s)[..., 0, :].clamp(-1, 1),
                              in_keys=[("observation", "state")], out_keys=["action"])
    rollout = env.rollout(6, policy, break_when_any_done=False)
    return rollout["next", "success"].any(1).float().mean().item()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=1000)
    args = parser.parse_args()
    net = train(args.steps)
    rate = evaluate(net)
    print(f"success rate of the flow-matching BC policy on ToyVLAEnv: {rate:.0%}")


if __name__ == "__main__":
    main()
