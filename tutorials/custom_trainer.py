"""Compose NowWAMLoss into your own training loop.

``NowWAMLoss`` is a TorchRL ``LossModule``: give it a TensorDict batch in the
canonical ``torchrl.data.vla`` layout (plus a latent and cached text features)
and it returns ``loss_*`` terms to sum. Here the batch comes straight from a
TorchRL env rollout, encoded by nowwam's tiny VAE and text encoder.

Run: ``python tutorials/custom_trainer.py [--steps N]`` (under a minute on a 2-core CPU).
"""
import argparse

parser = argparse.ArgumentParser(description="Train a tiny NowWAM with NowWAMLoss in a hand-written loop.")
parser.add_argument("--steps", type=int, default=150, help="optimisation steps (default: 150)")
args = parser.parse_args()
if args.steps < 1:
    parser.error(f"--steps must be >= 1, got {args.steps}")

# heavy imports after the command line, so --help answers at once
import torch
from torchrl.envs.custom import ToyVLAEnv

from nowwam.modules import NowWAM
from nowwam.modules.encoders import Flux2LatentEncoder, LatentEncoderModule, Qwen3TextEncoder, TextEncoderModule
from nowwam.objectives import NowWAMLoss

torch.manual_seed(0)
env = ToyVLAEnv(action_dim=4, state_dim=8, image_shape=(3, 32, 64), success_steps=3, batch_size=[32], seed=0)
encode_image = LatentEncoderModule(Flux2LatentEncoder.tiny(), wrist_image_key=None)  # [32,3,32,64] -> [32,128,2,4]
encode_text = TextEncoderModule(Qwen3TextEncoder.tiny(hidden_size=16, head_dim=8, max_length=24))  # 3 x 16 = 48 dims

# --- data: one env step per sample; the expert chunk repeats the target shown in the state
batch = encode_text(encode_image(env.reset()))
batch["vla_action", "chunk"] = batch["observation", "state"][:, None, 4:8].expand(32, 16, 4).clone()
batch["action_is_pad"] = torch.zeros(32, 16, dtype=torch.bool)

# --- model, loss, optimiser: everything else is your loop
model = NowWAM.tiny(state_dim=8, action_dim=4)
loss_fn = NowWAMLoss(model)  # NowWAM defaults: current-frame denoising, shifted sigma (s=0.25), 0.5/1.0 weights
optim = torch.optim.AdamW(model.parameters(), lr=1e-3)
for step in range(args.steps):
    losses = loss_fn(batch[torch.randint(0, 32, (8,))])
    total = sum(v for k, v in losses.items() if k.startswith("loss_"))
    optim.zero_grad()
    total.backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
    optim.step()
    if step % 25 == 0 or step == args.steps - 1:
        print(f"step {step:3d}  action {losses['action_mse']:.4f}  denoise {losses['denoise_mse']:.4f}  "
              f"mean sigma {losses['sigma_mean']:.2f}")
