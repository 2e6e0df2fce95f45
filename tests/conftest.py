"""Test set-up: float64 for the gradient checks, and a persistent compile cache."""

import os

import jax

jax.config.update("jax_enable_x64", True)
_cache = os.environ.get("JAXCAUSTICS_TEST_CACHE", os.path.join(os.path.dirname(__file__), "..", ".pytest_cache", "jax"))
jax.config.update("jax_compilation_cache_dir", os.path.abspath(_cache))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
