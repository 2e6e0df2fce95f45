"""`jaxcaustics bench design`: freeform caustic design on photographs and a logo, per method.

Targets: scikit-image's `camera`, `astronaut` (luminance) and `coffee` (luminance, centre
square) photographs and `inverse.logo_target`, at 128² and 256² (`--quick`: 64², `camera`
and the logo, fewer iterations). Methods (each `fit_heightfield` with its defaults otherwise):

- `adam`: the tutorial's set-up (`method="adam"`, flat start, 3 coarse-to-fine stages);
- `smooth`: Large Steps' parameterisation and Adam from flat water (`init="flat"`);
- `transport`: the same from the Poisson transport start (the default of `fit_heightfield`).

Then the physical variants (`physical`), at 64² (`--quick`: 32²) on `camera` and the logo:
the free heightfield (the default fit), slope-bounded (`slope_bound=SLOPE_BOUND`), the
initial heights of a water run (`water_steps=WATER_STEPS`), droplets
(`inverse.fit_drop_design`: `DROPS` drops falling during `WATER_STEPS` updates) and the same
drops all falling at update 0 (`drops-at-once`) — the last two are surfaces the water makes
from rest by itself.

Per resolution, the default method's fits once more as one batch (`fit_heightfield_batch`,
the batch sharded over `jax.devices()`; `jaxcaustics bench design --host-devices K` splits
the host CPU into K devices): seconds per target and the largest difference from the fits
one by one.

Per fit: SSIM and PSNR against the target, wall seconds (the first fit of each method and
resolution compiles: it is flagged `compiled`; the logo goes first so that the photographs
time warm), iterations, the largest slope and height the design needs, and the grain
across the target's flat regions (`inverse.losses.flat_grain`). Writes
`<out>/design.json`, `<out>/design.png` (SSIM against time) and, at the full size, the fit
pictures `<out>/design_<target>_<R>.png` (fitted caustic | target | convergence).
"""

from __future__ import annotations

import os
import platform
import time


METHODS = {
    "adam": dict(method="adam", init="flat"),
    "smooth": dict(method="smooth", init="flat"),
    "transport": dict(method="smooth", init="transport"),
}


SLOPE_BOUND = 0.5
"""Slope bound of the `slope-bounded` variant (dimensionless; gentle water waves)."""

WATER_STEPS, DROPS = 16, 64
"""Updates of the water-run and droplet variants; drops of the droplet variant."""


def variants(quick: bool) -> dict:
    """Name → `(fit function name, options)` of the physical variants."""
    its = 100 if quick else 300
    return {
        "free": ("fit_heightfield", dict(iterations=2 * its)),
        "slope-bounded": ("fit_heightfield", dict(iterations=2 * its, slope_bound=SLOPE_BOUND,
                                                  slope_weight=100.0)),
        "water-run": ("fit_heightfield", dict(iterations=2 * its, water_steps=WATER_STEPS)),
        "droplets": ("fit_drop_design", dict(n_drops=DROPS, steps=WATER_STEPS, iterations=its)),
        "drops-at-once": ("fit_drop_design", dict(n_drops=DROPS, steps=WATER_STEPS,
                                                  iterations=its, fit_time=False)),
    }


def physical(resolution: int, names=("logo", "camera"), quick: bool = False, out=None) -> list:
    """Fit each physical variant to each target at `resolution`; **returns** result rows
    (SSIM, PSNR, seconds with compile, slope and height needed). Prints a table."""
    import inverse as inv

    rows = []
    print(f"physical variants at {resolution}²:")
    print(f"{'target':<11}{'variant':>15}{'SSIM':>7}{'PSNR':>7}{'s':>8}{'its':>6}{'slope':>7}{'max|h|':>8}")
    for name, target in targets(resolution, names).items():
        for variant, (fn, opts) in variants(quick).items():
            t0 = time.perf_counter()
            fit = getattr(inv, fn)(target, **opts)
            seconds = time.perf_counter() - t0
            row = {"target": name, "resolution": resolution, "variant": variant, "ssim": fit.ssim,
                   "psnr": fit.psnr, "seconds": seconds, "iterations": fit.iterations,
                   "max_slope": fit.max_slope, "max_height": fit.max_height,
                   "compiled": name == names[0], "options": {k: v for k, v in opts.items()}}
            rows.append(row)
            print(f"{name:<11}{variant:>15}{fit.ssim:>7.3f}{fit.psnr:>7.2f}{seconds:>8.1f}"
                  f"{fit.iterations:>6}{fit.max_slope:>7.2f}{fit.max_height:>8.3f}"
                  f"{'  (compiles)' if row['compiled'] else ''}", flush=True)
    return rows


def batched(resolution: int, names, method: str, opts: dict, loop: dict) -> dict:
    """All targets at `resolution` as one `fit_heightfield_batch` (sharded over
    `jax.devices()`; run twice, the first run compiles), against the same fits one by one
    (`loop[name, method] = (fit, seconds)`): **returns** the devices, rows per device,
    seconds per target (first and warm), and the largest height and SSIM differences from
    the one-by-one fits (float32: descent amplifies round-off differently batched, so the
    heights differ by more than round-off while the quality does not)."""
    import numpy as np

    import inverse as inv

    images = list(targets(resolution, names).values())
    t0 = time.perf_counter()
    inv.fit_heightfield_batch(images, **opts)
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    batch = inv.fit_heightfield_batch(images, **opts)
    warm = time.perf_counter() - t0
    ones = [loop[n, method][0] for n in names]
    row = {"resolution": resolution, "method": method, "targets": list(names),
           "devices": list(batch.devices), "shards": [list(s) for s in batch.shards],
           "first_seconds_per_target": first / len(names),
           "seconds_per_target": warm / len(names),
           "loop_warm_seconds": [loop[n, method][1] for n in names[1:]],
           "max_height_difference": max(float(np.max(np.abs(b.height - f.height)))
                                        for b, f in zip(batch.fits, ones)),
           "ssim": [b.ssim for b in batch.fits], "loop_ssim": [f.ssim for f in ones]}
    dssim = max(abs(a - b) for a, b in zip(row["ssim"], row["loop_ssim"]))
    print(f"batch of {len(names)} at {resolution}² over {len(batch.devices)} device(s): "
          f"{row['seconds_per_target']:.1f} s per target warm ({row['first_seconds_per_target']:.1f} "
          f"s compiling; one by one, warm: {', '.join(f'{x:.1f}' for x in row['loop_warm_seconds'])} "
          f"s); SSIM within {dssim:.3f} and heights within {row['max_height_difference']:.1e} "
          f"of the one-by-one fits", flush=True)
    return row


def targets(resolution: int, names=None) -> dict:
    """Name → `(R, R)` luminance targets (mean 1) for the benchmark."""
    import skimage.data as data

    import inverse as inv

    def square(a):
        h, w = a.shape[:2]
        s = min(h, w)
        return a[(h - s) // 2:(h - s) // 2 + s, (w - s) // 2:(w - s) // 2 + s]

    make = {
        "logo": lambda: inv.logo_target(resolution),
        "camera": lambda: inv.prepare_target(data.camera().astype(float), resolution),
        "astronaut": lambda: inv.prepare_target(data.astronaut().astype(float), resolution),
        "coffee": lambda: inv.prepare_target(square(data.coffee()).astype(float), resolution),
    }
    return {k: make[k]() for k in (names or make)}


def main(args) -> int:
    import jax

    import inverse as inv
    from inverse.losses import flat_grain
    from inverse.plot import write_summary
    from jaxcaustics.files import write_json
    from jaxcaustics.image import write_figure

    quick = bool(getattr(args, "quick", False))
    out = os.fspath(getattr(args, "out", "bench"))
    os.makedirs(out, exist_ok=True)
    sizes = (64,) if quick else (128, 256)
    names = ("logo", "camera") if quick else ("logo", "camera", "astronaut", "coffee")
    extra = {"adam": dict(iterations=60), "smooth": dict(iterations=200),
             "transport": dict(iterations=200)} if quick else {}
    report = {"machine": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
              "load_average": os.getloadavg(), "jax": jax.__version__,
              "backend": jax.default_backend(), "methods": {k: v | extra.get(k, {}) for k, v in METHODS.items()},
              "fits": []}
    print(f"design bench: {', '.join(names)} at {', '.join(f'{r}²' for r in sizes)} "
          f"(load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cpus)")
    print(f"{'target':<11}{'R':>5}{'method':>11}{'SSIM':>7}{'PSNR':>7}{'s':>8}{'its':>6}"
          f"{'slope':>7}{'max|h|':>8}{'grain':>7}")
    report["batches"] = []
    for r in sizes:
        loop = {}
        for name, target in targets(r, names).items():
            for method, opts in METHODS.items():
                opts = opts | extra.get(method, {})
                t0 = time.perf_counter()
                fit = inv.fit_heightfield(target, **opts)
                seconds = time.perf_counter() - t0
                loop[name, method] = (fit, seconds)
                row = {"target": name, "resolution": r, "method": method, "ssim": fit.ssim,
                       "psnr": fit.psnr, "seconds": seconds, "iterations": fit.iterations,
                       "max_slope": fit.max_slope, "max_height": fit.max_height,
                       "loss": fit.loss, "compiled": name == names[0],
                       "grain": flat_grain(fit.image, fit.target)}
                report["fits"].append(row)
                print(f"{name:<11}{r:>5}{method:>11}{fit.ssim:>7.3f}{fit.psnr:>7.2f}"
                      f"{seconds:>8.1f}{fit.iterations:>6}{fit.max_slope:>7.2f}{fit.max_height:>8.3f}"
                      f"{row['grain']:>7.3f}"
                      f"{'  (compiles)' if row['compiled'] else ''}", flush=True)
                if method == "transport":
                    pic = os.path.join(out, f"design_{name}_{r}.png")
                    write_summary(pic, fit.image / fit.image.mean(), fit.target, fit.history,
                                  fit.stage_ends)
        default = METHODS["transport"] | extra.get("transport", {})
        report["batches"].append(batched(r, names, "transport", default, loop))
        path = os.path.join(out, "design.json")
        write_json(path, report)  # after each size: a partial run still leaves its rows
    report["physical"] = physical(32 if quick else 64, quick=quick)
    write_json(path, report)
    write_figure(os.path.join(out, "design.png"), figure(report["fits"]), dpi=100)
    print(f"wrote {path} and {os.path.join(out, 'design.png')}")
    return 0


def figure(rows):
    """SSIM against wall seconds, one colour per method, one marker per resolution."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7, 4.5), layout="constrained")
    ax = fig.subplots()
    colours = {"adam": "tab:gray", "smooth": "tab:blue", "transport": "tab:red"}
    markers = {64: "s", 128: "o", 256: "^"}
    for row in rows:
        ax.scatter(row["seconds"], row["ssim"], color=colours.get(row["method"], "k"),
                   marker=markers.get(row["resolution"], "x"),
                   facecolors="none" if row["compiled"] else None)
        ax.annotate(row["target"], (row["seconds"], row["ssim"]), fontsize=7,
                    xytext=(3, 2), textcoords="offset points")
    for m, c in colours.items():
        ax.scatter([], [], color=c, label=m)
    for r, mk in markers.items():
        if any(row["resolution"] == r for row in rows):
            ax.scatter([], [], color="k", marker=mk, label=f"{r}²")
    ax.set_xscale("log")
    ax.set_xlabel("wall seconds per fit (hollow: includes compiling)")
    ax.set_ylabel("SSIM against the target")
    ax.set_title("freeform caustic design: quality against time")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    return fig
