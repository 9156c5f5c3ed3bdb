"""Accuracy tests run in float64: x64 is on for the whole suite, with strict dtype
promotion so an accidental float32 (or int) mix is an error, not a silent cast."""

import os

os.environ.setdefault("MPLBACKEND", "Agg")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_dtype_promotion", "strict")
