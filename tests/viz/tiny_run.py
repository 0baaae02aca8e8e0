"""A small real policy + camera env for the viz tests (no simulator).

The policy is the real chain (tiny FLUX.2 VAE -> latent, tiny Qwen3 -> text features,
tiny NowWAM actor); the env is the harness's fake LIBERO env with two cameras added.
"""
import sys
from pathlib import Path

import torch
from torchrl.data import Unbounded

sys.path.insert(0, str(Path(__file__).parents[1] / "eval"))
from fake_env import FakeLiberoEnv  # noqa: E402

from nowwam.modules import NowWAM  # noqa: E402
from nowwam.modules.encoders import Flux2LatentEncoder, LatentEncoderModule, Qwen3TextEncoder, TextEncoderModule  # noqa: E402
from nowwam.modules.policy import NowWAMActor, make_nowwam_policy  # noqa: E402

SIZE = 32  # per camera: a 2 x 4 latent token grid with the tiny 16x VAE


class CameraEnv(FakeLiberoEnv):
    """The fake env plus agent-view and wrist cameras showing a moving bright square."""

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        spec = self.observation_spec["observation"]
        spec["image"] = Unbounded(shape=(3, SIZE, SIZE), dtype=torch.uint8)
        spec["wrist_image"] = Unbounded(shape=(3, SIZE, SIZE), dtype=torch.uint8)

    def _obs(self, success):
        out = super()._obs(success)
        image = torch.full((3, SIZE, SIZE), 40, dtype=torch.uint8)
        x = (4 * self._t) % (SIZE - 8)
        image[:, 8:16, x : x + 8] = 255
        out["observation", "image"] = image
        out["observation", "wrist_image"] = image.flip(-1)
        return out


def camera_env_fn(task, **env_options):
    return CameraEnv(**{**env_options, **task.options})


def tiny_policy(head="regression", seed=0):
    torch.manual_seed(seed)
    model = NowWAM.tiny(head=head).eval()
    text = Qwen3TextEncoder.tiny(hidden_size=16, head_dim=8, max_length=32)
    actor = NowWAMActor(model, generator=torch.Generator().manual_seed(0))
    policy = make_nowwam_policy(actor, LatentEncoderModule(Flux2LatentEncoder.tiny(), size=SIZE), TextEncoderModule(text))
    return policy, model


def camera_tasks(n_clean=2, levels=(1, 3)):
    """Real harness tasks on the camera env: clean ones and offline-perturbation ones with levels."""
    from nowwam.eval import EvalTask

    tasks = [EvalTask("libero_goal", i, name=f"t{i}", seed=i, options={"succeed_at": 5 + 10 * i, "max_episode_steps": 20})
             for i in range(n_clean)]
    for j, level in enumerate(levels):
        tasks.append(EvalTask("libero_goal", 0, name="t0", category="camera", seed=10 + j, options={
            "succeed_at": 4 if level == 1 else None, "max_episode_steps": 16,
            "perturbations": [{"type": "camera", "level": level}]}))
    return tasks


def perturbable_env_fn(task, **env_options):
    options = {k: v for k, v in task.options.items() if k != "perturbations"}  # the fake env has no camera to move
    return CameraEnv(**{**env_options, **options})


def make_run(run_dir, steps=6, eval_every=3):
    """A real (tiny) run folder: Trainer + CSVLogger logs with periodic eval, checkpoint, config,
    harness records, videos and attention maps. About 10 s on one CPU core."""
    import json

    from torchrl.data import LazyTensorStorage, ReplayBuffer
    from torchrl.record.loggers import CSVLogger

    from nowwam.eval import evaluate
    from nowwam.training import EpochShuffleSampler, ExperimentConfig, Trainer, build_loss, build_model
    from nowwam.training.bundle import EncoderSpec, write_policy_bundle
    from nowwam.viz import AttentionRolloutRecorder

    sys.path.insert(0, str(Path(__file__).parents[1] / "training"))
    from toy_run import toy_dataset

    run_dir = Path(run_dir)
    cfg = ExperimentConfig()
    cfg.optim.lr, cfg.optim.warmup_steps, cfg.optim.ema_decay = 3e-3, 2, 0.9
    cfg.train.steps, cfg.train.batch_size, cfg.train.ckpt_every, cfg.train.eval_every = steps, 4, steps, eval_every
    cfg.train.out_dir, cfg.train.device, cfg.train.log_every = str(run_dir), "cpu", 1
    torch.manual_seed(0)
    model = build_model(cfg.model)
    text = Qwen3TextEncoder.tiny(hidden_size=16, head_dim=8, max_length=32)
    image = Flux2LatentEncoder.tiny()

    def policy_of(m):
        actor = NowWAMActor(m, generator=torch.Generator().manual_seed(0))
        return make_nowwam_policy(actor, LatentEncoderModule(image, size=SIZE), TextEncoderModule(text))

    def eval_fn(m, step):
        recs = evaluate(camera_tasks(2, ()), run_dir / f"eval_step{step:08d}" / "eval_records.jsonl",
                        policy=policy_of(m), env_fn=perturbable_env_fn)
        return {"success_rate": sum(r["success"] for r in recs) / len(recs)}

    rb = ReplayBuffer(storage=LazyTensorStorage(16), sampler=EpochShuffleSampler(seed=7), batch_size=4)
    rb.extend(toy_dataset(model))
    trainer = Trainer(build_loss(model, cfg.loss, apply_noiser=False), rb, cfg, eval_fn=eval_fn,
                      logger=CSVLogger(exp_name="train", log_dir=str(run_dir / "logs")))
    trainer.train()
    trainer.save()
    (run_dir / "config.json").write_text(cfg.to_json())
    write_policy_bundle(run_dir, cfg, EncoderSpec(backbone="flux2", image_size=SIZE, text_hidden_layers=(1, 2, 3),
                                                  tiny_text={"hidden_size": 16, "head_dim": 8, "max_length": 32}))
    eval_model = trainer.eval_model.eval()
    recorder = AttentionRolloutRecorder(policy_of(eval_model), eval_model, SIZE, execute=12)
    records = evaluate(camera_tasks(), run_dir / "eval_records.jsonl", policy=recorder, env_fn=perturbable_env_fn,
                       video_dir=run_dir / "videos")
    recorder.save(run_dir / "attention", names=[Path(r["video"]).stem for r in records])
    (run_dir / "run_info.json").write_text(json.dumps({"parameters": sum(p.numel() for p in model.parameters()),
                                                       "data": {"frames": 16, "tasks": ["toy"]}}))
    return run_dir, records, recorder
