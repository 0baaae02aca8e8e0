"""Two processes asking for the same latent cache at once: one builds, the other waits and reuses it."""
import multiprocessing as mp
import time

import torch

from nowwam.data import build_cache
from nowwam.folder_lock import exclusive


def _slow_encode(x):
    time.sleep(0.05)  # long enough that the two processes overlap
    return x.float().mean((-1, -2)) * 2


def _build(root, out):
    cache = build_cache(root, torch.arange(96).reshape(24, 2, 2), _slow_encode, cache_id="enc", dataset_fingerprint="fp",
                        resolution=(2, 2), batch_size=4, progress=False)
    out.put(cache.data["observation", "latent"].tolist())


def test_concurrent_builders_of_one_cache_agree(tmp_path):
    ctx = mp.get_context("spawn")
    out = ctx.Queue()
    procs = [ctx.Process(target=_build, args=(tmp_path, out)) for _ in range(2)]
    for p in procs:
        p.start()
    results = [out.get(timeout=120) for _ in procs]
    for p in procs:
        p.join(30)
        assert p.exitcode == 0
    expected = (torch.arange(96).reshape(24, 2, 2).float().mean((-1, -2)) * 2).tolist()
    assert results[0] == results[1] == expected


def test_the_lock_is_released_by_an_exception(tmp_path):
    target = tmp_path / "frames"
    try:
        with exclusive(target):
            raise RuntimeError("builder failed")
    except RuntimeError:
        pass
    with exclusive(target):  # would block forever if the lock were still held by this process's handle
        pass
