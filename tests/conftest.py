"""Test set-up: float64 for the gradient checks; JAX's persistent compile cache only on request;
tests marked `alone` (wall-clock latency bounds) run while no other test runs.

jaxlib 0.10's CPU executable serialisation (the persistent cache's write) aborted a worker
process intermittently in full runs (`Fatal Python error: Aborted` in
`compilation_cache.put_executable_and_time`), so the suite runs without the cache unless
`JAXCAUSTICS_TEST_CACHE` names a folder for it; the command line's own cache
(`jaxcaustics.compile_cache`) is opted out here for the same reason.

`JAXCAUSTICS_TEST_TIMES=FILE` appends each test's CPU, wall and XLA-compile seconds to FILE (JSON lines), a
profile of the suite that a loaded machine distorts less than `--durations`.

The suite is compile-bound, so XLA's CPU backend compiles with LLVM's optimisation level 0
(`--xla_backend_optimization_level=0`; an `XLA_FLAGS` that names the option wins): it cut the
CPU time of the caustics-refine and water-adjoint files from 198 to 152 s with the same
results. Fusions are emitted by XLA's classic elemental IR emitter
(`--xla_cpu_use_fusion_emitters=false`; again an `XLA_FLAGS` naming it wins): the MLIR fusion
emitters, jaxlib 0.10's default, compiled the frame renderer's gather-heavy passes in about
3× the CPU time (a test_frame renderer's first two frames 27.7 → 9.9 CPU-s; the pictures
equal to 1e-14 in float64). Benchmarks and the command line keep XLA's defaults.
"""

import fcntl
import json
import os
import time

for _flag in ("--xla_backend_optimization_level=0", "--xla_cpu_use_fusion_emitters=false"):
    if _flag.split("=")[0] not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + _flag).strip()

import jax  # noqa: E402  (after XLA_FLAGS: the backend reads it when it starts)
import pytest  # noqa: E402

jax.config.update("jax_enable_x64", True)
os.environ.setdefault("JAXCAUSTICS_NO_COMPILE_CACHE", "1")
if os.environ.get("JAXCAUSTICS_TEST_CACHE"):
    jax.config.update("jax_compilation_cache_dir", os.path.abspath(os.environ["JAXCAUSTICS_TEST_CACHE"]))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)


def pytest_configure(config):
    config.addinivalue_line(
        "markers", "alone: a wall-clock bound; runs while the other workers run no test")


_COMPILE_SECONDS = [0.0]  # XLA compile time in this process (a profile's "compile_s")


def _count_compile(event, seconds, **_):
    if event == "/jax/core/compile/backend_compile_duration":
        _COMPILE_SECONDS[0] += seconds


if os.environ.get("JAXCAUSTICS_TEST_TIMES"):
    jax.monitoring.register_event_duration_secs_listener(_count_compile)


def _cpu_seconds():
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


@pytest.hookimpl(hookwrapper=True, tryfirst=True)
def pytest_runtest_protocol(item, nextitem):
    """Every test, with its fixtures' set-up and teardown, holds a shared lock on a file all
    workers see; an `alone` test takes it exclusively, so it starts once the other worker's
    current test has ended and the other worker waits until it is done (a load test's frame
    ages measure the viewer, not a neighbour compiling on the same 2 cores)."""
    times = os.environ.get("JAXCAUSTICS_TEST_TIMES")
    if times:  # a profile of the suite: each test's CPU time (XLA's threads, subprocesses)
        cpu, wall, compile_s = _cpu_seconds(), time.perf_counter(), _COMPILE_SECONDS[0]
    if not os.environ.get("PYTEST_XDIST_WORKER"):
        yield
    else:
        lock = item.config._tmp_path_factory.getbasetemp().parent / "alone.lock"
        with open(lock, "a") as f:
            fcntl.flock(f, fcntl.LOCK_EX if item.get_closest_marker("alone") else fcntl.LOCK_SH)
            try:
                yield
            finally:
                fcntl.flock(f, fcntl.LOCK_UN)
    if times:
        row = {"test": item.nodeid, "cpu_s": _cpu_seconds() - cpu,
               "wall_s": time.perf_counter() - wall, "compile_s": _COMPILE_SECONDS[0] - compile_s}
        with open(times, "a") as f:
            f.write(json.dumps(row) + "\n")
