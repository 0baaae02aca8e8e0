"""A trivial bridge server for the bridge tests: numpy only, loaded by path by the worker."""
import os
import sys
import time

import numpy as np


class Toy:
    #: what the bridge serves; ``helper`` below is public and callable but not served
    BRIDGE_METHODS = ("step", "raise_error", "crash", "hang", "pid", "unpicklable", "big", "_private")

    def __init__(self, scale=1.0, fail_init=False):
        if fail_init:
            raise ImportError("toy server: a module the simulator needs is missing")
        self.scale = float(scale)
        self.steps = 0
        print("toy server: this print must not corrupt the message stream")

    def info(self):
        return {"kind": "toy"}

    def step(self, action):
        self.steps += 1
        return {"obs": (action * self.scale).astype(np.float32), "steps": self.steps, "image": np.zeros((2, 3, 3), np.uint8)}

    def raise_error(self):
        raise ValueError("bad action for the toy")

    def crash(self):
        print("toy server: about to crash", file=sys.stderr, flush=True)
        os._exit(3)

    def hang(self):
        time.sleep(600)

    def pid(self):
        return os.getpid()

    def helper(self):
        return {"reached": True}

    def _private(self):
        return {"reached": True}

    def unpicklable(self):
        return {"x": np.array([object()], dtype=object)}

    def big(self, n):
        # two arrays: a reader that fails on the first leaves the second in the pipe
        return {"first": np.zeros(int(n), np.uint8), "second": np.ones(int(n), np.uint8)}


class Bare:
    """A server that does not list the methods it serves."""

    def step(self):
        return {}
