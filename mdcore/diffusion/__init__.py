"""Diffusion: schedule, step arithmetic, generation loop, conditioning."""
