"""Test set-up: float64 for the gradient checks; JAX's persistent compile cache only on request.

jaxlib 0.10's CPU executable serialisation (the persistent cache's write) aborted a worker
process intermittently in full runs (`Fatal Python error: Aborted` in
`compilation_cache.put_executable_and_time`), so the suite runs without the cache unless
`JAXCAUSTICS_TEST_CACHE` names a folder for it; the command line's own cache
(`jaxcaustics.compile_cache`) is opted out here for the same reason.
"""

import os

import jax

jax.config.update("jax_enable_x64", True)
os.environ.setdefault("JAXCAUSTICS_NO_COMPILE_CACHE", "1")
if os.environ.get("JAXCAUSTICS_TEST_CACHE"):
    jax.config.update("jax_compilation_cache_dir", os.path.abspath(os.environ["JAXCAUSTICS_TEST_CACHE"]))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
