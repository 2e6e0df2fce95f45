"""`jaxcaustics bench water`: throughput of `simulate` against in-place numpy, gradient cost
(the adjoint gradient beside plain checkpointed autodiff of the same loop), and reverse-mode
memory against the number of steps.

Units: throughput in cell-updates per second (one cell, one step of the `v, h` update); times
in seconds; memory in bytes (MiB in the table). The numpy baseline runs the same float32 update
with reflecting edges in the same process, timed interleaved with ours, so the ratio (ours /
numpy, higher is faster) is robust to the machine's speed drifting; ratios are medians of the
per-repeat ratios.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time

import numpy as np

from jaxcaustics.files import write_json

SIZES, QUICK_SIZES = (128, 256, 512, 1024), (64, 128)
CELL_UPDATES_PER_CALL = 20_000_000  # steps per call ≈ this / N² (at least MIN_STEPS)
MIN_STEPS = 48  # amortises dispatch and the scan set-up at large N
MEMORY_N, MEMORY_STEPS, MEMORY_TARGET = 256, (10_000, 100_000), 2 * 1024**3
QUICK_MEMORY_STEPS = (1_000, 10_000)
BYTES_PER_CELL_UPDATE = 16  # float32: read h, v and write h, v once (the bandwidth floor)
FLOPS_PER_CELL_UPDATE = 10  # the two-level update as written: 4 adds, 3 muls, 3 add/subs
PEAK_GHZ = 2.6
FLOPS_PER_CYCLE = {"avx512f": 64, "avx2": 32, None: 8}
"""float32 FLOP per cycle and core: 2 FMA units × lanes (16 with AVX-512, 8 with AVX2) × 2;
SSE only: 8."""
GRADIENTS = ("adjoint", "autodiff")
"""`adjoint`: `jax.grad` through `simulate` (the adjoint scheme); `autodiff`: plain
block-checkpointed autodiff of the same time loop (what `simulate` did before, and still does
for the cotangents of `k`, `λ`)."""


def _vector_isa() -> str | None:
    """The widest float32 FMA vector extension this CPU reports (`/proc/cpuinfo`, Linux)."""
    try:
        with open("/proc/cpuinfo") as f:
            flags = next((line.split(":", 1)[1].split() for line in f if line.startswith("flags")), [])
    except OSError:
        flags = []
    if "avx512f" in flags:
        return "avx512f"
    if "avx2" in flags and "fma" in flags:
        return "avx2"
    return None if flags else "avx2"  # flags unknown (not Linux): assume a common AVX2 machine


def arithmetic_peak() -> float:
    """The machine's float32 arithmetic peak, FLOP/s: cores × clock × FMA width (an upper bound:
    the update's adds and muls are not all FMAs). On the 2-core AVX2 machine of the README:
    2 × 2.6 GHz × 32 = 166 GFLOP/s (the bench once assumed AVX-512, twice that)."""
    return (os.cpu_count() or 1) * PEAK_GHZ * 1e9 * FLOPS_PER_CYCLE[_vector_isa()]


def _loss_fn(method, state, params, steps):
    """`h ↦ Σ h_final²` through `simulate` (`adjoint`) or plain autodiff (`autodiff`)."""
    import jax.numpy as jnp

    import jaxcaustics as jc
    from jaxcaustics import water_adjoint

    v = state.velocity
    if method == "adjoint":
        def loss(h):
            return jnp.sum(jc.simulate(jc.WaterState(h, v), params, steps).height ** 2)
    else:
        k = params.coupling.astype(v.dtype)
        lam = params.attenuation.astype(v.dtype)

        def loss(h):
            out = water_adjoint._plain(params.boundary, steps, None, h, v, k, lam, None,
                                       jnp.zeros((), jnp.int32))
            return jnp.sum(out[0] ** 2)
    return loss


def numpy_simulate(h, v, k, lam, steps, lap=None):
    """The update in place on float arrays `h`, `v` (reflecting edges), `steps` times.

    Preallocated scratch, in-place ufuncs with `out=`: the fair plain-numpy baseline.
    """
    lap = np.empty_like(h) if lap is None else lap
    for _ in range(steps):
        np.multiply(h, -4, out=lap)
        np.add(lap[1:], h[:-1], out=lap[1:])
        np.add(lap[:-1], h[1:], out=lap[:-1])
        np.add(lap[:, 1:], h[:, :-1], out=lap[:, 1:])
        np.add(lap[:, :-1], h[:, 1:], out=lap[:, :-1])
        lap[0] += h[0]  # clamped edges: the missing neighbour is the cell itself
        lap[-1] += h[-1]
        lap[:, 0] += h[:, 0]
        lap[:, -1] += h[:, -1]
        np.multiply(lap, k, out=lap)
        np.add(v, lap, out=v)
        np.multiply(v, lam, out=v)
        np.add(h, v, out=h)
    return h, v


def _median_times(fns, repeats):
    """Interleaved wall times: `{name: [seconds, ...]}`, each fn called once per repeat."""
    times = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            t = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t)
    return times


def bench_size(n, repeats):
    """One row: throughput of ours and numpy at `n`², their ratio, compile time, grad multiple."""
    import jax
    import jax.numpy as jnp

    import jaxcaustics as jc

    steps = max(MIN_STEPS, CELL_UPDATES_PER_CALL // (n * n))
    rng = np.random.default_rng(0)
    h0 = (0.1 * rng.standard_normal((n, n))).astype(np.float32)
    v0 = np.zeros_like(h0)
    params = jc.WaterParams()
    state = jc.WaterState(jnp.asarray(h0), jnp.asarray(v0))
    k, lam = np.float32(params.coupling), np.float32(params.attenuation)

    t = time.perf_counter()
    out = jc.simulate(state, params, steps)
    out.height.block_until_ready()
    first = time.perf_counter() - t

    # Sanity: the baseline computes the same thing.
    hn, vn = numpy_simulate(h0.copy(), v0.copy(), k, lam, steps)
    err = float(np.max(np.abs(np.asarray(out.height) - hn)))
    assert err < 1e-4, f"numpy baseline disagrees with simulate at N={n}: {err}"

    grads, grad_first = {}, {}
    for method in GRADIENTS:
        grads[method] = jax.jit(jax.grad(_loss_fn(method, state, params, steps)))
        t = time.perf_counter()
        grads[method](state.height).block_until_ready()
        grad_first[method] = time.perf_counter() - t
    g_adj, g_ad = (np.asarray(grads[m](state.height)) for m in GRADIENTS)
    # The pullback alone (the cotangent of the final height given): what the adjoint scheme
    # costs; a gradient of a loss adds the forward run that the loss's cotangent needs.
    vjp = jax.jit(lambda h, ct: jax.vjp(
        lambda h: jc.simulate(jc.WaterState(h, state.velocity), params, steps).height,
        h)[1](ct)[0])
    vjp(state.height, state.height).block_until_ready()
    grad_diff = float(np.max(np.abs(g_adj - g_ad)) / np.max(np.abs(g_ad)))

    hb, vb, lap = h0.copy(), v0.copy(), np.empty_like(h0)
    fns = {
        "ours": lambda: jc.simulate(state, params, steps).height.block_until_ready(),
        "numpy": lambda: numpy_simulate(hb, vb, k, lam, steps, lap),
        "grad": lambda: grads["adjoint"](state.height).block_until_ready(),
        "grad_autodiff": lambda: grads["autodiff"](state.height).block_until_ready(),
        "vjp": lambda: vjp(state.height, state.height).block_until_ready(),
    }
    times = _median_times(fns, repeats)
    med = {name: float(np.median(ts)) for name, ts in times.items()}
    ratio = float(np.median(np.array(times["numpy"]) / np.array(times["ours"])))
    grad_x = float(np.median(np.array(times["grad"]) / np.array(times["ours"])))
    grad_ad_x = float(np.median(np.array(times["grad_autodiff"]) / np.array(times["ours"])))
    vjp_x = float(np.median(np.array(times["vjp"]) / np.array(times["ours"])))
    cells = n * n * steps
    return {
        "n": n,
        "steps_per_call": steps,
        "ours_cell_updates_per_s": cells / med["ours"],
        "numpy_cell_updates_per_s": cells / med["numpy"],
        "ratio_ours_over_numpy": ratio,
        "ours_s_per_call": med["ours"],
        "numpy_s_per_call": med["numpy"],
        "compile_s": max(0.0, first - med["ours"]),
        "grad_compile_s": max(0.0, grad_first["adjoint"] - med["grad"]),
        "grad_s_per_call": med["grad"],
        "grad_over_forward": grad_x,
        "vjp_s_per_call": med["vjp"],
        "vjp_over_forward": vjp_x,
        "grad_autodiff_compile_s": max(0.0, grad_first["autodiff"] - med["grad_autodiff"]),
        "grad_autodiff_s_per_call": med["grad_autodiff"],
        "grad_autodiff_over_forward": grad_ad_x,
        "grad_adjoint_vs_autodiff_max_rel_diff": grad_diff,
        "effective_bandwidth_GBps": cells * BYTES_PER_CELL_UPDATE / med["ours"] / 1e9,
        "fraction_of_arithmetic_peak": cells * FLOPS_PER_CELL_UPDATE / med["ours"]
        / arithmetic_peak(),
        "max_abs_diff_vs_numpy": err,
    }


E2E_N, E2E_STEPS, E2E_RESOLUTION = 128, 60, 128


def bench_end_to_end(repeats):
    """Drops `θ` (3 × (x, z, r, s)) → `E2E_STEPS` updates of `E2E_N`² water → floor caustics
    `E2E_RESOLUTION`² → squared error: gradient (in `θ`) / forward, with the adjoint water
    gradient and with plain checkpointed autodiff of the same water loop (the caustics part is
    the same in both)."""
    import jax
    import jax.numpy as jnp

    import jaxcaustics as jc
    from jaxcaustics import water_adjoint

    n, steps, res = E2E_N, E2E_STEPS, E2E_RESOLUTION
    theta = jnp.asarray([[-0.35, -0.2, 0.1, 0.04], [0.3, 0.25, 0.08, 0.03],
                         [0.05, -0.45, 0.12, 0.05]], jnp.float32)
    zero, when = jnp.zeros((n, n), jnp.float32), jnp.zeros((3,), jnp.int32)
    target = jnp.ones((res, res), jnp.float32)

    def heights(theta):
        drops = jc.Drops(theta[:, :2], theta[:, 2], theta[:, 3], when)
        return jc.simulate(jc.rest_state(n), jc.WaterParams(), steps, drops=drops).height

    def heights_autodiff(theta):
        drops = (theta[:, :2], theta[:, 2], theta[:, 3], when)
        return water_adjoint._plain("reflect", steps, None, zero, zero, jnp.float32(0.5),
                                    jnp.float32(0.995), drops, jnp.zeros((), jnp.int32))[0]

    def loss(theta, water=heights):
        return jnp.sum((jc.floor_caustics(water(theta), resolution=res) - target) ** 2)

    fns = {"forward": jax.jit(loss), "adjoint": jax.jit(jax.grad(loss)),
           "autodiff": jax.jit(jax.grad(lambda t: loss(t, heights_autodiff)))}
    for f in fns.values():
        jax.block_until_ready(f(theta))
    a, b = (np.asarray(fns[k](theta)) for k in ("adjoint", "autodiff"))
    times = _median_times({k: (lambda f=f: jax.block_until_ready(f(theta)))
                           for k, f in fns.items()}, repeats)
    t = {k: np.array(v) for k, v in times.items()}
    return {
        "n": n, "steps": steps, "resolution": res,
        "forward_s": float(np.median(t["forward"])),
        "grad_over_forward": float(np.median(t["adjoint"] / t["forward"])),
        "grad_autodiff_over_forward": float(np.median(t["autodiff"] / t["forward"])),
        "grad_adjoint_vs_autodiff_max_rel_diff": float(np.max(np.abs(a - b)) / np.max(np.abs(b))),
    }


def _memory_probe(method: str, steps: int) -> None:
    """(Run in a fresh process.) Reverse mode (`method` in `GRADIENTS`) through `steps` updates
    at `MEMORY_N`², float32: prints JSON with the peak RSS (bytes), XLA's compiled temp size
    and the gradient's run time (compile apart)."""
    import resource

    import jax
    import jax.numpy as jnp

    import jaxcaustics as jc

    n = MEMORY_N
    rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    params = jc.WaterParams()
    h = 0.1 * jax.random.normal(jax.random.key(0), (n, n), jnp.float32)
    state = jc.WaterState(h, jnp.zeros_like(h))
    compiled = jax.jit(jax.grad(_loss_fn(method, state, params, steps))).lower(h).compile()
    mem = compiled.memory_analysis()
    # The process's peak RSS is set by imports and compilation; what the run itself holds
    # (a stored trajectory) shows as the growth of the current RSS while it runs, sampled.
    rss_start = _current_rss()
    peak, done = [rss_start], threading.Event()

    def sample():
        while not done.wait(0.002):
            peak[0] = max(peak[0], _current_rss())

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    t = time.perf_counter()
    g = compiled(h).block_until_ready()
    elapsed = time.perf_counter() - t
    done.set()
    sampler.join()
    peak[0] = max(peak[0], _current_rss())
    print(json.dumps({
        "method": method,
        "n": n,
        "steps": steps,
        "peak_rss_bytes": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024,
        "rss_before_jax_work_bytes": rss_before,
        "xla_temp_bytes": getattr(mem, "temp_size_in_bytes", None),
        "rss_growth_during_run_bytes": peak[0] - rss_start,
        "grad_s": elapsed,
        "grad_finite": bool(jnp.all(jnp.isfinite(g))),
    }))


def _current_rss() -> int:
    """Resident set size of this process now, bytes (Linux `/proc/self/statm`; 0 elsewhere)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return 0


def bench_memory(method: str, steps: int):
    """Run `_memory_probe` in a subprocess (its own peak RSS); returns its JSON plus the target."""
    code = ("from jaxcaustics.benchmarks.water import _memory_probe; "
            f"_memory_probe({method!r}, {int(steps)})")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=1800)
    if proc.returncode != 0:
        return {"method": method, "steps": steps,
                "error": proc.stderr.strip().splitlines()[-1:] or ["failed"]}
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    result["target_bytes"] = MEMORY_TARGET
    result["within_target"] = result["peak_rss_bytes"] <= MEMORY_TARGET
    return result


def main(args) -> int:
    """Run the benchmark, print a table, write `<args.out>/water.json`."""
    import jax

    quick = bool(args.quick)
    sizes, repeats = (QUICK_SIZES, 3) if quick else (SIZES, 7)
    print(f"water bench ({'quick' if quick else 'full'}): float32, reflecting edges, "
          f"{jax.devices()[0].device_kind} ({os.cpu_count()} cores, load average "
          f"{os.getloadavg()[0]:.1f}); gradients: adjoint (simulate) and checkpointed autodiff")
    header = (f"{'N':>5} {'steps':>6} {'ours Mcell/s':>13} {'numpy Mcell/s':>14} {'ratio':>6} "
              f"{'compile s':>9} {'adj ×fwd':>8} {'vjp ×fwd':>8} {'autodiff ×fwd':>13} {'GB/s eff':>8} "
              f"{'% peak':>6}")
    print(header)
    rows = []
    for n in sizes:
        r = bench_size(n, repeats)
        rows.append(r)
        print(f"{n:>5} {r['steps_per_call']:>6} {r['ours_cell_updates_per_s'] / 1e6:>13.0f} "
              f"{r['numpy_cell_updates_per_s'] / 1e6:>14.0f} {r['ratio_ours_over_numpy']:>6.2f} "
              f"{r['compile_s']:>9.2f} {r['grad_over_forward']:>8.2f} "
              f"{r['vjp_over_forward']:>8.2f} "
              f"{r['grad_autodiff_over_forward']:>13.2f} "
              f"{r['effective_bandwidth_GBps']:>8.1f} "
              f"{100 * r['fraction_of_arithmetic_peak']:>6.1f}", flush=True)
    result = {"quick": quick, "dtype": "float32", "boundary": "reflect", "repeats": repeats,
              "load_average_1min": os.getloadavg()[0],
              "arithmetic_peak_flops": arithmetic_peak(), "vector_isa": _vector_isa(),
              "flops_per_cell_update": FLOPS_PER_CELL_UPDATE,
              "rows": rows, "target_ratio": 2.0}
    e2e = bench_end_to_end(repeats if quick else 15)
    result["end_to_end"] = e2e
    print(f"end to end (drops → {e2e['steps']} steps at {e2e['n']}² → caustics "
          f"{e2e['resolution']}²): forward {1e3 * e2e['forward_s']:.1f} ms, gradient "
          f"{e2e['grad_over_forward']:.2f}× (checkpointed autodiff water: "
          f"{e2e['grad_autodiff_over_forward']:.2f}×)", flush=True)
    memory = []
    for steps in (QUICK_MEMORY_STEPS if quick else MEMORY_STEPS):
        for method in GRADIENTS:
            m = bench_memory(method, steps)
            memory.append(m)
            if "error" in m:
                print(f"reverse-mode memory probe ({method}, {steps} steps) failed: {m['error']}")
            else:
                print(f"reverse mode ({method:>8}), {m['steps']:>6} steps at {m['n']}²: peak RSS "
                      f"{m['peak_rss_bytes'] / 2**20:.0f} MiB, growth while running "
                      f"{m['rss_growth_during_run_bytes'] / 2**20:.1f} MiB (XLA temp "
                      f"{(m['xla_temp_bytes'] or 0) / 2**20:.1f} MiB), target 2048 MiB: "
                      f"{'ok' if m['within_target'] else 'OVER'}; {m['grad_s']:.1f} s",
                      flush=True)
    result["memory"] = memory
    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, "water.json")
    write_json(path, result)
    print(f"wrote {path}")
    return 0
