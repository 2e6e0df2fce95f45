"""Test set-up: float64 for the gradient checks; JAX's persistent compile cache only on request;
tests marked `alone` (wall-clock latency bounds) run while no other test runs.

jaxlib 0.10's CPU executable serialisation (the persistent cache's write) aborted a worker
process intermittently in full runs (`Fatal Python error: Aborted` in
`compilation_cache.put_executable_and_time`), so the suite runs without the cache unless
`JAXCAUSTICS_TEST_CACHE` names a folder for it; the command line's own cache
(`jaxcaustics.compile_cache`) is opted out here for the same reason.
"""

import fcntl
import os

import jax
import pytest

jax.config.update("jax_enable_x64", True)
os.environ.setdefault("JAXCAUSTICS_NO_COMPILE_CACHE", "1")
if os.environ.get("JAXCAUSTICS_TEST_CACHE"):
    jax.config.update("jax_compilation_cache_dir", os.path.abspath(os.environ["JAXCAUSTICS_TEST_CACHE"]))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)


def pytest_configure(config):
    config.addinivalue_line(
        "markers", "alone: a wall-clock bound; runs while the other workers run no test")


@pytest.hookimpl(hookwrapper=True, tryfirst=True)
def pytest_runtest_protocol(item, nextitem):
    """Every test, with its fixtures' set-up and teardown, holds a shared lock on a file all
    workers see; an `alone` test takes it exclusively, so it starts once the other worker's
    current test has ended and the other worker waits until it is done (a load test's frame
    ages measure the viewer, not a neighbour compiling on the same 2 cores)."""
    if not os.environ.get("PYTEST_XDIST_WORKER"):
        yield
        return
    lock = item.config._tmp_path_factory.getbasetemp().parent / "alone.lock"
    with open(lock, "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX if item.get_closest_marker("alone") else fcntl.LOCK_SH)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)
