"""`jaxcaustics bench inverse`: drop-fit success rate and time per solver; freeform ms/iteration.

Over random synthetic targets (fixed seeds) with 1–3 drops (centres in ±0.6, at least 0.3
apart, radius 0.08–0.2, |strength| 0.015–0.04 of random sign), each solver fits from the
matched-filter start. A fit succeeds when every true drop has a fitted one (optimal matching)
within 0.02 world units with strength within 5 %. Wall times are per fit; the first fit of
each drop count compiles and is reported apart (`compile_fits`), the median is over the rest.
`--quick`: 4 targets with 1–2 drops on 48² water, a single stage. Results go to `<out>/inverse.json` (atomically) and a table on stdout.

The pool distribution (`run_pools`) is the harder one: 2–8 drops (a third of them dents) falling
over the first half of 100–300-update runs at 128² and 256², targets from the simulator and
from the exact photon tracer, stored as 8-bit PNGs keep them; success is every drop within
0.02 (centre), 3 updates (fall) and 10 % (strength); failures are drawn to
`<out>/pool_fail_<k>.png`; first-run and warm times are reported apart.
"""

from __future__ import annotations

import os
import platform
import time

import numpy as np

SOLVERS = ("gauss-newton", "levenberg-marquardt", "bfgs")


def random_drops(rng: np.random.Generator, m: int) -> np.ndarray:
    """`(m, 4)` drops `(x, z, radius, strength)` for a benchmark target."""
    while True:
        c = rng.uniform(-0.6, 0.6, (m, 2))
        d = [np.linalg.norm(c[i] - c[j]) for i in range(m) for j in range(i)]
        if not d or min(d) > 0.3:
            break
    r = rng.uniform(0.08, 0.2, m)
    s = rng.choice([-1.0, 1.0], m) * rng.uniform(0.015, 0.04, m)
    return np.column_stack([c, r, s])


def recovery(true: np.ndarray, fitted: np.ndarray) -> tuple[float, float]:
    """(max centre error, max relative strength error) under the optimal drop matching."""
    from scipy.optimize import linear_sum_assignment

    d = np.linalg.norm(true[:, None, :2] - fitted[None, :, :2], axis=-1)
    i, j = linear_sum_assignment(d)
    return float(d[i, j].max()), float(np.max(np.abs(fitted[j, 3] - true[i, 3]) / np.abs(true[i, 3])))


def main(args) -> int:
    import jax

    import inverse as inv
    from jaxcaustics.files import write_json

    quick = bool(getattr(args, "quick", False))
    out = os.fspath(getattr(args, "out", "bench"))
    os.makedirs(out, exist_ok=True)
    # --quick: 4 targets with 1-2 drops on 48² water, one full-resolution stage (the run is
    # compile-bound: one compilation per solver, drop count and stage).
    n, steps, count = (48, 24, 4) if quick else (128, 60, 20)
    schedule = ((n, 0.0),) if quick else None
    solvers = SOLVERS
    targets = []
    for k in range(count):
        rng = np.random.default_rng(1000 + k)
        m = 1 + k % (2 if quick else 3)
        true = random_drops(rng, m)
        targets.append((true, inv.synthetic_target(true, n, steps)))
    report = {"machine": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
              "jax": jax.__version__, "backend": jax.default_backend(), "water": n,
              "map": n, "steps": steps, "targets": count, "solvers": {}}
    print(f"inverse bench: {count} targets, {n}² water / {n}² maps, {steps} steps")
    print(f"{'solver':<22}{'success':>9}{'median s':>10}{'median it':>11}{'compile fits s':>16}")
    for solver in solvers:
        rows, seen = [], set()
        for k, (true, target) in enumerate(targets):
            m = true.shape[0]
            fit = inv.fit_drops(target, m, steps=steps, solver=solver, seed=k, schedule=schedule)
            ce, se = recovery(true, fit.theta)
            rows.append({"drops": m, "success": bool(ce <= 0.02 and se <= 0.05),
                         "center_error": ce, "strength_error": se, "seconds": fit.wall_time,
                         "iterations": fit.iterations, "loss": fit.loss, "ssim": fit.ssim,
                         "result": fit.result, "compiled": m not in seen})
            seen.add(m)
        warm = [r for r in rows if not r["compiled"]] or rows
        summary = {
            "success_rate": float(np.mean([r["success"] for r in rows])),
            "median_seconds": float(np.median([r["seconds"] for r in warm])),
            "median_iterations": float(np.median([r["iterations"] for r in rows])),
            "compile_fits_seconds": [r["seconds"] for r in rows if r["compiled"]],
            "median_ssim": float(np.median([r["ssim"] for r in rows])),
            "fits": rows,
        }
        report["solvers"][solver] = summary
        print(f"{solver:<22}{100 * summary['success_rate']:>8.0f}%{summary['median_seconds']:>10.2f}"
              f"{summary['median_iterations']:>11.0f}"
              f"{' '.join(f'{s:.0f}' for s in summary['compile_fits_seconds']):>16}", flush=True)

    report["batch"] = _bench_batch(targets, steps, schedule)
    _bench_pools(report, out, quick)

    r = 64 if quick else 128
    t0 = time.perf_counter()
    ff = inv.fit_heightfield(inv.logo_target(r), iterations=50 if quick else 200, time_stages=True)
    report["freeform"] = {"resolution": r, "iterations": ff.iterations, "ssim": ff.ssim,
                          "psnr": ff.psnr, "loss": ff.loss,
                          "ms_per_iteration": [1e3 * s for s in ff.seconds_per_iteration],
                          "wall_seconds": time.perf_counter() - t0}
    print(f"freeform logo {r}²: {ff.iterations} iterations, "
          f"{1e3 * ff.seconds_per_iteration[-1]:.1f} ms/iteration at {r}² (warm), SSIM {ff.ssim:.3f}")
    path = os.path.join(out, "inverse.json")
    write_json(path, report)
    print(f"wrote {path}")
    return 0


def _bench_batch(targets: list, steps: int, schedule, solver: str = "levenberg-marquardt") -> dict:
    """The easy targets again as batches (`fit_drops_batch`, one batch per drop count, the
    batch sharded over `jax.devices()`; `--host-devices K` splits the host CPU): success rate
    and warm seconds per target (each batch is run twice: the first compiles)."""
    import jax

    import inverse as inv

    rows = []
    for m in sorted({t.shape[0] for t, _ in targets}):
        group = [(t, img) for t, img in targets if t.shape[0] == m]
        images = [img for _, img in group]
        inv.fit_drops_batch(images, m, steps=steps, solver=solver, schedule=schedule)
        batch = inv.fit_drops_batch(images, m, steps=steps, solver=solver, schedule=schedule)
        for (true, _), fit in zip(group, batch.fits):
            ce, se = recovery(true, fit.theta)
            rows.append({"drops": m, "success": bool(ce <= 0.02 and se <= 0.05),
                         "seconds": batch.wall_time / len(group)})
    summary = {"solver": solver, "devices": [str(d) for d in jax.devices()],
               "success_rate": float(np.mean([r["success"] for r in rows])),
               "median_seconds_per_target": float(np.median([r["seconds"] for r in rows])),
               "fits": rows}
    print(f"{solver} as batches over {len(summary['devices'])} device(s): "
          f"{100 * summary['success_rate']:.0f}% success, "
          f"{summary['median_seconds_per_target']:.2f} s per target (warm)", flush=True)
    return summary


# --------------------------------------------------------------------------------------------
# Pools as people make them: many drops, some dents, different fall times, longer runs.

POOL_SIZES = (128, 256)
"""Water grids of the pool distribution (the map has the same resolution)."""

POOL_SOURCES = ("simulator", "reference")
"""Target makers: the fit's own forward model, and the exact photon tracer
(`jaxcaustics.reference.floor_caustics`) on the same heights (no inverse crime)."""


def pool_drops(rng: np.random.Generator, m: int, steps: int) -> np.ndarray:
    """`(m, 5)` rows `(x, z, radius, strength, fall step)`: centres in ±0.7 at least 0.25
    apart, radius 0.06–0.15, |strength| 0.015–0.04 with about a third dents, fall steps
    uniform over the first half of the run."""
    while True:
        c = rng.uniform(-0.7, 0.7, (m, 2))
        d = [np.linalg.norm(c[i] - c[j]) for i in range(m) for j in range(i)]
        if not d or min(d) > 0.25:
            break
    r = rng.uniform(0.06, 0.15, m)
    s = np.where(rng.uniform(size=m) < 1 / 3, -1.0, 1.0) * rng.uniform(0.015, 0.04, m)
    t = rng.integers(0, max(1, steps // 2), m).astype(np.float64)
    return np.column_stack([c, r, s, t])


def pool_target(rows: np.ndarray, n: int, steps: int, source: str) -> np.ndarray:
    """The floor caustic `(n, n)` of the pool `rows` as an 8-bit PNG keeps it (`[0, 2]` of
    the relative irradiance, `jaxcaustics simulate --caustics`), from `source`."""
    import jaxcaustics as jc
    from jaxcaustics import reference
    from jaxcaustics.caustics import model_refine

    drops = jc.Drops(rows[:, :2], rows[:, 2], rows[:, 3], rows[:, 4].astype(np.int32))
    h = jc.simulate(jc.rest_state(n), jc.WaterParams(), steps, drops=drops).height
    if source == "simulator":
        img = np.asarray(jc.floor_caustics(h, resolution=n, refine=model_refine(n)), np.float64)
    elif source == "reference":
        img = np.asarray(reference.floor_caustics(h, resolution=n, photons_per_pixel=16),
                         np.float64)
    else:
        raise ValueError(f"source must be one of {POOL_SOURCES}, got {source!r}")
    return np.round(np.clip(img / 2, 0, 1) * 255) / 255 * 2


def pool_recovery(true: np.ndarray, fitted: np.ndarray) -> dict:
    """Errors under the optimal drop matching: max centre error (world units), max fall-step
    error (updates), max relative strength error, and whether the counts agree."""
    from scipy.optimize import linear_sum_assignment

    if fitted.shape[0] == 0:
        return {"center": np.inf, "step": np.inf, "strength": np.inf, "count": False}
    d = np.linalg.norm(true[:, None, :2] - fitted[None, :, :2], axis=-1)
    i, j = linear_sum_assignment(d)
    fall = fitted[j, 4] if fitted.shape[1] == 5 else np.zeros(len(j))
    return {"center": float(d[i, j].max()) if len(i) == true.shape[0] else np.inf,
            "step": float(np.max(np.abs(fall - true[i, 4]))),
            "strength": float(np.max(np.abs(fitted[j, 3] - true[i, 3]) / np.abs(true[i, 3]))),
            "count": fitted.shape[0] == true.shape[0]}


def pool_success(rec: dict) -> bool:
    """The issue's criterion: every drop within 0.02 (centre), 3 updates (fall), 10 % (strength)."""
    return bool(rec["count"] and rec["center"] <= 0.02 and rec["step"] <= 3
                and rec["strength"] <= 0.1)


def pool_cases(count: int, quick: bool) -> list:
    """`count` pool cases `(rows, n, steps, source)` from fixed seeds; `quick`: 64²-96² water,
    2-3 drops, 40-80 updates (a smoke run)."""
    cases = []
    for k in range(count):
        rng = np.random.default_rng(2000 + k)
        if quick:
            n, steps, m = (64, 96)[k % 2], int(rng.integers(40, 81)), int(rng.integers(2, 4))
        else:
            n, steps, m = POOL_SIZES[k % 2], int(rng.integers(100, 301)), int(rng.integers(2, 9))
        source = POOL_SOURCES[(k // 2) % 2]
        cases.append((pool_drops(rng, m, steps), n, steps, source))
    return cases


def run_pools(out: str, count: int, quick: bool, warm: int = 2, cases=None) -> dict:
    """Fit every pool case with the defaults (its drop count given); the first `warm` cases are
    fitted twice in this process (their second run reuses the compiled programs: warm time;
    first minus warm ≈ compile). Failure pictures go to `<out>/pool_fail_<k>.png`. `cases`:
    the indices to fit (default all `count`)."""
    import inverse as inv
    from inverse.plot import write_drop_summary

    rows = []
    for k, (true, n, steps, source) in enumerate(pool_cases(count, quick)):
        if cases is not None and k not in cases:
            continue
        target = pool_target(true, n, steps, source)
        fit = inv.fit_drops(target, true.shape[0], steps=steps, seed=k)
        rec = pool_recovery(true, fit.theta)
        row = {"case": k, "size": n, "steps": steps, "drops": int(true.shape[0]),
               "dents": int(np.sum(true[:, 3] < 0)), "source": source,
               "success": pool_success(rec), "result": fit.result,
               "caustic_error": fit.caustic_error, "first_seconds": fit.wall_time,
               "stage_seconds": list(fit.stage_seconds), **{f"{a}_error": b for a, b in rec.items()
                                                           if a != "count"},
               "count_ok": rec["count"]}
        if k < warm:
            again = inv.fit_drops(target, true.shape[0], steps=steps, seed=k)
            row["warm_seconds"] = again.wall_time
        if not row["success"]:
            write_drop_summary(os.path.join(out, f"pool_fail_{k}.png"), fit)
        rows.append(row)
        print(f"  pool {k}: {n}² {steps} steps {true.shape[0]} drops ({row['dents']} dents) "
              f"{source:<9} {'ok  ' if row['success'] else 'FAIL'} centre {rec['center']:.3f} "
              f"step {rec['step']:.1f} strength {rec['strength']:.2f} error "
              f"{fit.caustic_error:.3f} {fit.wall_time:.0f} s", flush=True)
    warm_s = [r["warm_seconds"] for r in rows if "warm_seconds" in r]
    return {"cases": count, "success_rate": float(np.mean([r["success"] for r in rows])),
            "median_first_seconds": float(np.median([r["first_seconds"] for r in rows])),
            "median_warm_seconds": float(np.median(warm_s)) if warm_s else None,
            "median_compile_seconds": float(np.median([r["first_seconds"] - r["warm_seconds"]
                                                       for r in rows if "warm_seconds" in r]))
            if warm_s else None,
            "fits": rows}


def _bench_pools(report: dict, out: str, quick: bool) -> None:
    """The pool distribution beside the easy one: success rate, first-run and warm times."""
    count = 4 if quick else 12
    print(f"pools: {count} cases, {'64²/96², 40-80 steps, 2-3' if quick else '128²/256², 100-300 steps, 2-8'}"
          " drops (a third dents), fall steps over the first half, simulator and reference targets")
    pools = run_pools(out, count, quick)
    report["pools"] = pools
    warm = pools["median_warm_seconds"]
    print(f"pools: success {100 * pools['success_rate']:.0f}%, median first run "
          f"{pools['median_first_seconds']:.1f} s (compiling included), median warm "
          f"{'-' if warm is None else f'{warm:.1f}'} s", flush=True)
