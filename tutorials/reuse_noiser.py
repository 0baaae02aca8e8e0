"""Reuse nowwam's FlowNoiser in a policy that has nothing to do with NowWAM, on dm_control's reacher.

The task is dm_control's ``reacher-easy`` (a two-link MuJoCo arm must put its
fingertip on a randomly placed target) through TorchRL's
:class:`~torchrl.envs.DMControlWrapper`, seen from a 48x48 top-down camera.

1. **Demonstrations.** A scripted expert that reads privileged state (the
   fingertip-to-target offset) drives the arm; its executed actions get a
   little Gaussian noise so the data also shows how to recover from small
   mistakes, while the stored labels are the expert's clean actions (DART).
   Frames, proprioception (joint angles and velocities) and the next
   ``--chunk`` expert actions go into a TorchRL replay buffer.
2. **Two policies, one network.** A small conv encoder with a spatial softmax
   reads the pixels (the only place the target appears), an MLP reads the
   encoder's keypoints, the proprioception, a candidate action chunk and its
   noise level, and outputs a chunk.

   * *Flow-matching BC*: the replay buffer's transform is nowwam's
     :class:`~nowwam.modules.noiser.FlowNoiser` on the action chunk, so every
     sampled batch already carries the noisy chunk, its sigma and the velocity
     target. By default the network predicts the clean chunk from the noisy
     one (``--flow-prediction clean``; the velocity follows as
     ``(noisy - clean) / sigma``); ``--flow-prediction velocity`` regresses
     the noiser's velocity target directly. Either way it acts by integrating
     the velocity from pure noise with a few Euler steps.
   * *MSE BC* (the baseline): the same network, fed a zero chunk and sigma 0,
     regresses the expert chunk directly.
3. **Evaluation** in the simulator on the same ``--eval-episodes`` seeds for
   both policies and for the expert; the policies replan every control step
   and execute the first action of their chunk. A table prints the mean return
   (steps spent touching the target), the share of episodes that reached the
   target and the share that ended on it.

At the defaults (seed 0) one run printed, for expert / flow-matching BC / MSE BC, mean returns
53.8 / 12.1 / 35.0 and reached-the-target rates 100% / 45% / 90% over 20 episodes: with this
unimodal expert and ~2,500 steps of training the plain regression baseline is the stronger policy.

Nothing here imports a NowWAM model: the noiser is the only nowwam piece the
policy uses (the env and expert helpers live in :mod:`nowwam.envs.dmc_reacher`).

Run: ``python tutorials/reuse_noiser.py`` (about 2 CPU-minutes of work: 2-3 minutes on an idle 2-core machine;
``--help`` lists the knobs). Needs dm_control (``pip install -e ".[libero]"``)
and a headless OpenGL (``MUJOCO_GL=egl``, set by default).
"""
from __future__ import annotations

import argparse
import math
import time

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.data import LazyTensorStorage, ReplayBuffer

from nowwam.envs.dmc_reacher import ReacherExpert, make_reacher_env
from nowwam.keys import ACTION_CHUNK_KEY, ACTION_KEY, STATE_KEY
from nowwam.modules.flow import euler_sigmas
from nowwam.modules.noiser import FlowNoiser
from nowwam.progress_bar import progress_bar

ACTION_DIM, STATE_DIM = 2, 4
PIXELS_KEY = "pixels"
EXPERT_KEY = "expert_action"  # the clean label; ACTION_KEY holds the executed (noised) action
EVAL_SEED_OFFSET = 10_000  # evaluation seeds never overlap the demonstration seeds


# --------------------------------------------------------------------------- demonstrations
def chunk_labels(labels: torch.Tensor, chunk: int) -> torch.Tensor:
    """Stack the next ``chunk`` labels of every step; past the end, repeat the last one.

    Examples:
        >>> chunk_labels(torch.arange(3.0)[:, None], 2)[..., 0]
        tensor([[0., 1.],
                [1., 2.],
                [2., 2.]])
    """
    index = (torch.arange(labels.shape[0])[:, None] + torch.arange(chunk)).clamp(max=labels.shape[0] - 1)
    return labels[index]


def collect_demos(episodes: int, *, chunk: int, noise: float, seed: int, image_size: int,
                  time_limit: float) -> tuple[TensorDict, float]:
    """Roll the privileged expert out for ``episodes`` seeds and keep (pixels, state, chunk).

    Returns the flat dataset and the share of episodes in which the (noised)
    expert reached the target.
    """
    env = make_reacher_env(seed, image_size=image_size, time_limit=time_limit)
    gen = torch.Generator().manual_seed(seed)

    def noised(action: torch.Tensor) -> torch.Tensor:
        return (action + noise * torch.randn(action.shape, generator=gen)).clamp(-1.0, 1.0)

    actor = TensorDictSequential(
        ReacherExpert(action_key=EXPERT_KEY),
        TensorDictModule(noised, in_keys=[EXPERT_KEY], out_keys=[ACTION_KEY]),
    )
    parts, reached = [], 0
    for episode in progress_bar(range(episodes), desc="expert demonstrations", mininterval=2.0):
        env.set_seed(seed + episode)
        rollout = env.rollout(10_000, actor)
        reached += bool((rollout["next", "reward"] > 0).any())
        parts.append(TensorDict({
            PIXELS_KEY: rollout[PIXELS_KEY],
            STATE_KEY: rollout[STATE_KEY],
            ACTION_CHUNK_KEY: chunk_labels(rollout[EXPERT_KEY], chunk),
        }, batch_size=rollout.batch_size))
    env.close()
    return torch.cat(parts), reached / episodes


# --------------------------------------------------------------------------- the policy
class SpatialSoftmax(nn.Module):
    """Expected (x, y) image position of every feature channel: ``[B, C, H, W] -> [B, 2C]``.

    A learnt inverse temperature sharpens the per-channel attention maps (a
    flat softmax would pin every keypoint to the image centre early on).
    """

    def __init__(self, log_scale: float = 1.0) -> None:
        super().__init__()
        self.log_scale = nn.Parameter(torch.tensor(float(log_scale)))

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        b, c, h, w = features.shape
        weights = (features.flatten(2) * self.log_scale.exp()).softmax(-1).view(b, c, h, w)
        ys = torch.linspace(-1, 1, h, device=features.device)
        xs = torch.linspace(-1, 1, w, device=features.device)
        return torch.cat([(weights.sum(3) * ys).sum(-1), (weights.sum(2) * xs).sum(-1)], -1)


class ChunkPolicy(nn.Module):
    """Pixels + proprioception + (noisy chunk, sigma) -> chunk-shaped output.

    Trained with flow matching the output is the clean chunk or the velocity
    ``noise - chunk`` (see ``--flow-prediction``); trained with MSE it is the
    chunk itself (fed a zero chunk and sigma 0).
    """

    def __init__(self, chunk: int, hidden: int = 256, channels: int = 16, keypoints: int = 16) -> None:
        super().__init__()
        self.chunk = chunk
        self.encoder = nn.Sequential(
            nn.Conv2d(3, channels, 3, stride=2), nn.ReLU(),
            nn.Conv2d(channels, channels, 3), nn.ReLU(),
            nn.Conv2d(channels, keypoints, 3), SpatialSoftmax(),
        )
        in_dim = 2 * keypoints + 2 * 2 + 2 + chunk * ACTION_DIM + 8  # keypoints, cos/sin q, q', chunk, sigma
        self.head = nn.Sequential(
            nn.Linear(in_dim, hidden), nn.SiLU(), nn.Linear(hidden, hidden), nn.SiLU(),
            nn.Linear(hidden, chunk * ACTION_DIM),
        )

    def encode(self, pixels: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """Observation features: keypoints of the frame, joint angles as cos/sin, scaled velocities."""
        image = pixels.permute(0, 3, 1, 2).float() / 255.0
        angles, velocity = state[:, :2], state[:, 2:]
        return torch.cat([self.encoder(image), angles.cos(), angles.sin(), velocity / 5.0], -1)

    def head_forward(self, features: torch.Tensor, chunk: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
        freqs = 2.0 ** torch.arange(4, device=sigma.device) * math.pi
        sigma_embed = torch.cat([(sigma[:, None] * freqs).sin(), (sigma[:, None] * freqs).cos()], -1)
        out = self.head(torch.cat([features, chunk.flatten(1), sigma_embed], -1))
        return out.view(-1, self.chunk, ACTION_DIM)

    def forward(self, pixels, state, chunk, sigma) -> torch.Tensor:
        return self.head_forward(self.encode(pixels, state), chunk, sigma)


def _zeros_input(batch: int, chunk: int) -> tuple[torch.Tensor, torch.Tensor]:
    return torch.zeros(batch, chunk, ACTION_DIM), torch.zeros(batch)


def train(objective: str, demos: TensorDict, *, steps: int, batch_size: int, lr: float, chunk: int,
          seed: int, flow_prediction: str = "clean") -> ChunkPolicy:
    """Train one :class:`ChunkPolicy` with ``objective`` in ``{"flow", "mse"}``."""
    torch.manual_seed(seed)  # both objectives start from the same weights and see the same batches
    transform = None
    if objective == "flow":
        # The only nowwam piece: the buffer noises the action chunk along the flow, per sample.
        transform = FlowNoiser(in_key=ACTION_CHUNK_KEY, namespace="flow", shift=1.0,
                               generator=torch.Generator().manual_seed(seed + 1))
    rb = ReplayBuffer(storage=LazyTensorStorage(demos.shape[0]), batch_size=batch_size, transform=transform)
    rb.extend(demos)
    policy = ChunkPolicy(chunk)
    opt = torch.optim.AdamW(policy.parameters(), lr=lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    bar = progress_bar(range(steps), desc=f"train {objective}", unit="step", mininterval=2.0)
    for _ in bar:
        batch = rb.sample()
        if objective == "flow":
            pred = policy(batch[PIXELS_KEY], batch[STATE_KEY], batch["flow", "noisy"], batch["flow", "sigma"])
            target = batch["flow", "target"] if flow_prediction == "velocity" else batch[ACTION_CHUNK_KEY]
            loss = (pred - target).pow(2).mean()
        else:
            pred = policy(batch[PIXELS_KEY], batch[STATE_KEY], *_zeros_input(batch.shape[0], chunk))
            loss = (pred - batch[ACTION_CHUNK_KEY]).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        bar.set_postfix(loss=f"{loss.item():.4f}", refresh=False)
    print(f"[train {objective}] final batch loss {loss.item():.4f}")
    return policy.eval()


@torch.no_grad()
def act(policy: ChunkPolicy, objective: str, pixels: torch.Tensor, state: torch.Tensor, *,
        flow_steps: int, generator: torch.Generator, flow_prediction: str = "clean") -> torch.Tensor:
    """First action of the policy's chunk for one observation (``[H, W, 3]``, ``[4]``)."""
    features = policy.encode(pixels[None], state[None])
    if objective == "mse":
        chunk = policy.head_forward(features, *_zeros_input(1, policy.chunk))
    else:  # integrate the learnt velocity from sigma = 1 (noise) to sigma = 0 (a chunk)
        chunk = torch.randn(1, policy.chunk, ACTION_DIM, generator=generator)
        sigmas = euler_sigmas(flow_steps)
        for s, s_next in zip(sigmas[:-1], sigmas[1:]):  # s > 0 on every step
            out = policy.head_forward(features, chunk, s.expand(1))
            velocity = out if flow_prediction == "velocity" else (chunk - out) / s
            chunk = chunk + (s_next - s) * velocity
    return chunk[0, 0].clamp(-1.0, 1.0)


# --------------------------------------------------------------------------- evaluation
def evaluate(actor, *, episodes: int, seed: int, image_size: int, time_limit: float, desc: str) -> dict[str, float]:
    """Run ``actor`` (a TensorDict module writing ``"action"``) on ``episodes`` fixed seeds."""
    env = make_reacher_env(seed, image_size=image_size, time_limit=time_limit)
    returns, reached, at_end = [], [], []
    for episode in progress_bar(range(episodes), desc=f"evaluate {desc}", mininterval=2.0):
        env.set_seed(seed + EVAL_SEED_OFFSET + episode)
        reward = env.rollout(10_000, actor)["next", "reward"].squeeze(-1)
        returns.append(reward.sum().item())
        reached.append(float((reward > 0).any()))
        at_end.append(float(reward[-1] > 0))
    env.close()
    n = len(returns)
    mean = sum(returns) / n
    sem = (sum((r - mean) ** 2 for r in returns) / max(n - 1, 1) / n) ** 0.5
    return {"return": mean, "return_sem": sem, "reached": sum(reached) / n, "at_end": sum(at_end) / n}


def policy_actor(policy: ChunkPolicy, objective: str, *, flow_steps: int, seed: int,
                 flow_prediction: str = "clean") -> TensorDictModule:
    """The policy as a TorchRL actor; flow sampling noise comes from a seeded generator."""
    gen = torch.Generator().manual_seed(seed + 2)
    return TensorDictModule(
        lambda pixels, state: act(policy, objective, pixels, state, flow_steps=flow_steps, generator=gen,
                                  flow_prediction=flow_prediction),
        in_keys=[PIXELS_KEY, STATE_KEY], out_keys=[ACTION_KEY],
    )


# --------------------------------------------------------------------------- CLI
def positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {text}")
    return value


def nonnegative_float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value) or value < 0:
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text}")
    return value


def positive_float(text: str) -> float:
    value = nonnegative_float(text)
    if value == 0:
        raise argparse.ArgumentTypeError("must be > 0")
    return value


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        description="Train a flow-matching BC policy (with nowwam's FlowNoiser in the replay buffer) and an MSE "
                    "BC baseline from pixels on dm_control reacher-easy, then evaluate both in MuJoCo.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--demos", type=positive_int, default=300, help="expert episodes to record")
    parser.add_argument("--demo-time-limit", type=positive_float, default=1.0,
                        help="demonstration episode length in simulated seconds (the expert reaches in ~0.4 s; "
                             "many short episodes show the policy more target positions than a few long ones)")
    parser.add_argument("--demo-noise", type=nonnegative_float, default=0.3,
                        help="std of the Gaussian noise on the executed expert actions (labels stay clean)")
    parser.add_argument("--steps", type=positive_int, default=2500, help="training steps per policy")
    parser.add_argument("--batch-size", type=positive_int, default=64)
    parser.add_argument("--lr", type=positive_float, default=3e-3)
    parser.add_argument("--chunk", type=positive_int, default=4, help="actions per predicted chunk")
    parser.add_argument("--flow-steps", type=positive_int, default=8, help="Euler steps when sampling a chunk")
    parser.add_argument("--flow-prediction", choices=("clean", "velocity"), default="clean",
                        help="what the flow policy's network outputs: the clean chunk (velocity derived from it) "
                             "or the noiser's velocity target")
    parser.add_argument("--eval-episodes", type=positive_int, default=20,
                        help="evaluation episodes (the same seeds for every policy)")
    parser.add_argument("--image-size", type=positive_int, default=48, help="rendered frame height and width")
    parser.add_argument("--time-limit", type=positive_float, default=1.5,
                        help="evaluation episode length in simulated seconds (50 control steps per second)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=positive_int, default=1,
                        help="torch intra-op threads (the networks are tiny: more threads mostly add overhead)")
    return parser


def main(argv: list[str] | None = None) -> dict[str, dict[str, float]]:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.image_size < 16:
        parser.error(f"--image-size must be >= 16, got {args.image_size}")
    torch.set_num_threads(args.threads)
    start = time.perf_counter()
    common = dict(image_size=args.image_size, time_limit=args.time_limit)
    demos, expert_rate = collect_demos(args.demos, chunk=args.chunk, noise=args.demo_noise, seed=args.seed,
                                       image_size=args.image_size, time_limit=args.demo_time_limit)
    print(f"[demos] {args.demos} episodes, {demos.shape[0]} frames; the noised expert reached the target "
          f"in {expert_rate:.0%}")
    results = {"expert (privileged state)": evaluate(ReacherExpert(), episodes=args.eval_episodes, seed=args.seed,
                                                     desc="expert", **common)}
    names = {"flow": f"flow-matching BC ({args.flow_prediction})", "mse": "MSE regression BC"}
    for objective, name in names.items():
        policy = train(objective, demos, steps=args.steps, batch_size=args.batch_size, lr=args.lr,
                       chunk=args.chunk, seed=args.seed, flow_prediction=args.flow_prediction)
        actor = policy_actor(policy, objective, flow_steps=args.flow_steps, seed=args.seed,
                             flow_prediction=args.flow_prediction)
        results[name] = evaluate(actor, episodes=args.eval_episodes, seed=args.seed, desc=objective, **common)
    steps = round(args.time_limit * 50)
    print(f"\nreacher-easy from {args.image_size}x{args.image_size} pixels, {args.eval_episodes} episodes "
          f"(seeds {args.seed + EVAL_SEED_OFFSET}..{args.seed + EVAL_SEED_OFFSET + args.eval_episodes - 1}), "
          f"{steps} steps each")
    print(f"{'policy':<32} {'return (± s.e.)':>16} {'reached':>8} {'on target at end':>17}")
    for name, r in results.items():
        ret = f"{r['return']:.1f} ± {r['return_sem']:.1f}"
        print(f"{name:<32} {ret:>16} {r['reached']:>8.0%} {r['at_end']:>17.0%}")
    print(f"wall time {time.perf_counter() - start:.0f} s")
    return results


if __name__ == "__main__":
    main()
