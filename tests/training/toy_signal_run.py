"""The toy run of ``toy_run.py`` through ``Trainer.train()``, slowed down so a test can signal it mid-run.

Usage: python toy_signal_run.py OUT_DIR STEPS CKPT_EVERY SLEEP_S
Prints ``{"batch_for_step": k}`` (k = the step about to run, 1-based) on stdout before each step,
and ``{"done": N}`` when ``train()`` returns.
"""
from __future__ import annotations

import json
import sys
import time

import torch

from tests.training.toy_run import make_trainer

if __name__ == "__main__":
    out, steps, ckpt_every, sleep_s = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), float(sys.argv[4])
    torch.set_num_threads(1)
    trainer = None

    def slow_batch(batch):
        print(json.dumps({"batch_for_step": trainer.step + 1}), flush=True)
        time.sleep(sleep_s)
        return batch

    trainer = make_trainer(out, steps, ckpt_every, batch_transform=slow_batch)
    trainer.train()
    print(json.dumps({"done": trainer.step}), flush=True)
