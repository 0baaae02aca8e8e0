"""Pocket-sized pretrained FLUX.2-shaped generative stack (VAE + text-to-image DiT), trained offline."""
