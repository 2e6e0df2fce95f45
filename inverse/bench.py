"""`jaxcaustics bench inverse`: drop-fit success rate and time per solver; freeform ms/iteration.

Over random synthetic targets (fixed seeds) with 1–3 drops (centres in ±0.6, at least 0.3
apart, radius 0.08–0.2, |strength| 0.015–0.04 of random sign), each solver fits from the
matched-filter start. A fit succeeds when every true drop has a fitted one (optimal matching)
within 0.02 world units with strength within 5 %. Wall times are per fit; the first fit of
each drop count compiles and is reported apart (`compile_fits`), the median is over the rest.
`--quick`: 4 targets with 1–2 drops on 48² water, a single stage. Results go to `<out>/inverse.json` (atomically) and a table on stdout.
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
