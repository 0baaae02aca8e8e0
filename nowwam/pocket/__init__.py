"""Pocket-sized pretrained FLUX.2-shaped generative stack (VAE + text-to-image DiT), trained offline.

**Tutorial infrastructure, not part of the library API.** This package builds
the small stand-in for FLUX.2-klein that the CPU tutorial fine-tunes
(``tutorials/pretrain_pocket.py``); it has its own training loops and may
change or go without notice. A built stack ships in ``nowwam/pocket/shipped``
(float16 weights, a few held-out frames and a manifest: :mod:`nowwam.pocket.shipped`),
so the tutorial adapts a pretrained prior without building one first. The library (``nowwam.modules``, ``objectives``,
``data``, ``envs``, ``training``, ``eval``) never imports it.
"""
