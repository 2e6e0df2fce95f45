"""`jaxcaustics bench caustics`: run time against error of `floor_caustics`.

For water `N` and map `R` (and each method option: the splat `method` where the library has
several, `samples` at its default, twice it at N = 256, and `refine=2`, the heights' cubic
B-spline refinement, for `box` and `triangles` at every N up to `REFINE_MAX_N`), the table gives the median time per call
after jit (float32, 2 CPU cores here), compile times apart, the reverse-mode gradient (with
respect to the heights, of `sum(map²)`) as a multiple of the forward call, and the caustic
error `‖a − b‖ / ‖b − 1‖` (plain relative L2 `‖a − b‖ / ‖b‖` beside it) against the exact
photon tracer `jaxcaustics.reference.floor_caustics`, averaged over the default test suite
(`jaxcaustics.analytic.default_suite`, flat water left out: its modulation is zero).

Inputs: the fast method sees each surface sampled at `N` cell centres; the reference traces
the analytic surface (the droplets, which exist only as simulated heights, through the
bicubic interpolant of the finest `N` run). The reference is one map per surface at the
largest `R`, box-downsampled to the smaller ones (a pixel is the mean irradiance over its
square, so this is exact), traced twice with different seeds: their mean is the reference, and
half their difference estimates its own noise, reported per `R` beside the errors (and
subtracted in quadrature in `caustic_error_denoised`). Reference maps are cached under
`<out>/caustics_reference/`.

The error order with `N` at fixed `R` (`log(e(N₁)/e(N₂)) / log(N₂/N₁)` between successive
`N`, default samples) is printed per method and `R`, for the smooth (fold-free analytic)
surfaces `SMOOTH` and for the whole suite, from the denoised errors; `caustics.json` holds it
under `orders`. A reduced run (fewer sizes, fewer photons, some surfaces) is `args.sizes_n`,
`args.sizes_r`, `args.photons`, `args.surfaces` (attributes of `args`, for calls from Python).

The plot `<out>/caustics.png` (matplotlib) shows time against caustic error, log-log, one dot
per configuration (colour by method and samples, with a legend), the Pareto front joined by a
line, labels `N/R`; `<out>/caustics.json` holds every number.
"""

from __future__ import annotations

import statistics
import time
from pathlib import Path

import numpy as np

from jaxcaustics.files import atomic_path, write_json

SIZES_N, SIZES_R = (64, 128, 256, 512), (128, 256, 512, 1024)
QUICK_N, QUICK_R = (32, 64), (64, 128)
PHOTONS, QUICK_PHOTONS = 256, 16  # per pixel at the largest R, per seed
SEEDS = (0, 1)
TIME_BUDGET_S, QUICK_TIME_BUDGET_S = 0.6, 0.15  # per configuration and measurement
SMOOTH = ("bump_weak", "bump", "sines")  # fold-free analytic surfaces
REFINE_MAX_N = 256  # refine=2 rows up to this N (at 512² water it would be a 1024² mesh)


def _timeit(fn, arg, budget, min_reps=3, max_reps=40):
    times = []
    start = time.perf_counter()
    while len(times) < max_reps and (len(times) < min_reps or time.perf_counter() - start < budget):
        t0 = time.perf_counter()
        fn(arg).block_until_ready()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), len(times)


def _compile(fn, arg):
    t0 = time.perf_counter()
    fn(arg).block_until_ready()
    return time.perf_counter() - t0


def _suite(n_fine):
    """name → the analytic surface (or the fine simulated run's bicubic interpolant) that the
    reference traces."""
    from jaxcaustics import analytic

    return {name: s if isinstance(s, analytic.Surface) else analytic.Interpolated(s)
            for name, s in analytic.default_suite(n_fine).items() if name != "flat"}


def _reference(surfaces_, r, photons, cache: Path, quiet=False, n_fine=None):
    """name → (mean map (r, r), noise map estimate) at resolution r, cached (the simulated
    surfaces' files also keyed by `n_fine`, the size they were simulated at)."""
    from jaxcaustics import analytic, reference

    cache.mkdir(parents=True, exist_ok=True)
    out = {}
    for name, s in surfaces_.items():
        maps = []
        for seed in SEEDS:
            simulated = n_fine is not None and isinstance(s, analytic.Interpolated)
            path = cache / f"{name}{f'_N{n_fine}' if simulated else ''}_R{r}_P{photons}_s{seed}.npy"
            if path.exists():
                maps.append(np.load(path))
                continue
            t0 = time.perf_counter()
            m = np.asarray(reference.floor_caustics(s, resolution=r, photons_per_pixel=photons, seed=seed))
            with atomic_path(path) as tmp:
                np.save(tmp, m)
            if not quiet:
                print(f"  reference {name} R={r} P={photons} seed={seed}: {time.perf_counter() - t0:.1f} s", flush=True)
            maps.append(m)
        a, b = (m.astype(np.float64) for m in maps)
        out[name] = (0.5 * (a + b), 0.5 * (a - b))
    return out


def _box(a, f):
    if f == 1:
        return a
    r = a.shape[0] // f
    return a.reshape(r, f, r, f).mean(axis=(1, 3))


def _pareto(points):
    """Indices of the points not dominated in (time, error) (both lower is better)."""
    front = []
    for i, (t, e) in enumerate(points):
        if not any((t2 <= t and e2 <= e) and (t2 < t or e2 < e) for j, (t2, e2) in enumerate(points) if j != i):
            front.append(i)
    return sorted(front, key=lambda i: points[i][0])


def _orders(rows, ns, rs):
    """Error orders with N at fixed R between successive N, per method and refinement (the
    default samples; `refine=2` rows too), from the denoised per-surface errors: over `SMOOTH`
    and over the whole suite."""

    def denoised(row, names):
        per = row["per_surface"]
        return float(np.mean([np.sqrt(max(per[k]["caustic_error"] ** 2 - per[k]["reference_noise"] ** 2, 0.0))
                              for k in names if k in per]))

    out = []
    for method, refine in sorted({(r["method"], r.get("refine", 1)) for r in rows}):
        for r in rs:
            by_n = {row["n"]: row for row in rows if row["method"] == method and row["r"] == r
                    and row.get("refine", 1) == refine and (row["default"] or refine > 1)}
            for n1, n2 in zip(ns, ns[1:]):
                if n1 not in by_n or n2 not in by_n:
                    continue
                a, b = by_n[n1], by_n[n2]
                order = lambda names: float(np.log(denoised(a, names) / max(denoised(b, names), 1e-12)) / np.log(n2 / n1))  # noqa: E731
                out.append(dict(method=method, refine=refine, r=r, n=[n1, n2], smooth=order(SMOOTH),
                                suite=order(list(a["per_surface"]))))
    return out


def pareto_figure(rows):
    """A matplotlib `Figure`: time per call against caustic error, log-log, one marker per
    configuration (colour by method option), the Pareto front joined, points labelled `N/R`."""
    from matplotlib.figure import Figure
    from matplotlib.ticker import FormatStrFormatter

    fig = Figure(figsize=(10, 7), layout="constrained")
    ax = fig.add_subplot()
    t = np.array([r["time_s"] for r in rows]) * 1e3
    e = np.array([max(r["caustic_error"], 1e-6) for r in rows]) * 100
    for k, key in enumerate(sorted({r["option"] for r in rows})):
        idx = [i for i, r in enumerate(rows) if r["option"] == key]
        ax.scatter(t[idx], e[idx], s=40, color=f"C{k % 10}", label=key, zorder=3)
    front = _pareto(list(zip(t, e)))
    ax.plot(t[front], e[front], color="0.2", lw=1.5, zorder=2, label="Pareto front")
    ax.scatter(t[front], e[front], s=110, facecolors="none", edgecolors="0.1", zorder=4)
    for i, r in enumerate(rows):
        ax.annotate(f"{r['n']}/{r['r']}", (t[i], e[i]), xytext=(5, 4), textcoords="offset points",
                    fontsize=8)
    ax.set_xscale("log")
    ax.set_yscale("log")
    for axis in (ax.xaxis, ax.yaxis):  # plain numbers (0.2 ms, 30 %), not 2×10⁻¹
        axis.set_major_formatter(FormatStrFormatter("%g"))
        axis.set_minor_formatter(FormatStrFormatter("%g"))
    ax.set_xlabel("time per call, forward after jit (ms)")
    ax.set_ylabel("caustic error ‖a − b‖ / ‖b − 1‖ against the reference (%)")
    ax.set_title("floor_caustics: caustic error against run time (labels N/R; ringed: Pareto front)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(loc="best")
    return fig


def _plot(rows, path: Path):
    """Write `pareto_figure(rows)` to `path` (atomically, verified)."""
    from jaxcaustics.image import write_figure

    write_figure(path, pareto_figure(rows), dpi=110)


RENOU_N, RENOU_R, RENOU_TARGET_S = 512, 1536, 1 / 60


def renou_frame(repeats: int = 21) -> dict:
    """Renou's size: one frame of 512² water (one `simulate` step) → 1536² floor map (`box`),
    float32, one jit; median seconds per frame (compile apart) and per floor map alone, in
    this process as its allocator stands (`host_memory`).

    The water carries three droplets' rings (60 steps), so footprints are not flat.
    """
    import jax
    import jax.numpy as jnp

    import jaxcaustics as jc

    n, r = RENOU_N, RENOU_R
    drops = jc.Drops(jnp.asarray([[-0.3, 0.2], [0.4, -0.1], [0.0, 0.5]], jnp.float32), 0.08, 0.02,
                     jnp.zeros((3,), jnp.int32))
    params = jc.WaterParams()
    state = jc.simulate(jc.rest_state(n), params, 60, drops=drops)

    def frame(state):
        return jc.floor_caustics(jc.simulate(state, params, 1).height, resolution=r)

    fns = {"frame": jax.jit(frame), "map": jax.jit(lambda h: jc.floor_caustics(h, resolution=r))}
    args = {"frame": state, "map": state.height}
    compile_s = {k: _compile(f, args[k]) for k, f in fns.items()}
    times = {k: [] for k in fns}
    for _ in range(repeats):  # interleaved, so that both see the same machine
        for k, f in fns.items():
            t0 = time.perf_counter()
            f(args[k]).block_until_ready()
            times[k].append(time.perf_counter() - t0)
    frame_s = statistics.median(times["frame"])
    return dict(n=n, r=r, repeats=repeats, frame_s=frame_s, map_s=statistics.median(times["map"]),
                frames_per_s=1.0 / frame_s, target_s=RENOU_TARGET_S,
                compile_frame_s=compile_s["frame"])


def _renou_in_child(keep_freed_memory: bool, repeats: int) -> dict:
    """`renou_frame` in a fresh Python process: with glibc's allocator as a process starts
    (`keep_freed_memory=False`), or after `host_memory.keep_freed_memory()`."""
    import json
    import os
    import subprocess
    import sys

    from jaxcaustics import host_memory

    code = ("import json; from jaxcaustics import host_memory; "
            "from jaxcaustics.benchmarks.caustics import renou_frame; "
            f"kept = host_memory.keep_freed_memory() if {keep_freed_memory} else False; "
            f"print(json.dumps(dict(renou_frame({repeats}), host_memory_kept=kept)))")
    env = dict(os.environ)
    env.pop(host_memory.OPT_OUT, None)
    out = subprocess.run([sys.executable, "-c", code], env=env, check=True, capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def renou_side_by_side(rounds: int = 2, repeats: int = 11) -> dict:
    """`renou_frame` with glibc's default allocator and with freed memory kept
    (`host_memory`), each in fresh processes, alternating `rounds` times; the best median
    per setting, and the ratio default / kept of the maps' times."""
    runs = {"default": [], "kept": []}
    for _ in range(rounds):
        for name in runs:
            runs[name].append(_renou_in_child(name == "kept", repeats))
    best = {name: min(rs, key=lambda d: d["map_s"]) for name, rs in runs.items()}
    return dict(best["kept"], default_allocator=best["default"],
                map_s_by_run={name: [d["map_s"] for d in rs] for name, rs in runs.items()},
                default_over_kept=best["default"]["map_s"] / best["kept"]["map_s"])


def _report_renou(renou: dict) -> dict:
    """Print `renou_side_by_side`'s result (one line); returns it."""
    import os

    base = renou["default_allocator"]
    print(f"\nRenou's size ({renou['n']}² water + 1 step → {renou['r']}² map, box), freed memory kept "
          f"(host_memory): {1e3 * renou['frame_s']:.1f} ms per frame ({renou['frames_per_s']:.0f} frames/s; "
          f"map alone {1e3 * renou['map_s']:.1f} ms; target {1e3 * RENOU_TARGET_S:.1f} ms); glibc's "
          f"default allocator {1e3 * base['frame_s']:.1f} / {1e3 * base['map_s']:.1f} ms "
          f"(map ×{renou['default_over_kept']:.2f}); load average {os.getloadavg()[0]:.1f}", flush=True)
    return renou


def renou_main(args) -> int:
    """`jaxcaustics bench renou`: `renou_side_by_side` alone; writes `<out>/renou.json`."""
    out = Path(getattr(args, "out", None) or ".")
    out.mkdir(parents=True, exist_ok=True)
    quick = bool(getattr(args, "quick", False))
    renou = _report_renou(renou_side_by_side(rounds=1 if quick else 2, repeats=3 if quick else 11))
    write_json(out / "renou.json", dict(renou, quick=quick), indent=1)
    print(f"wrote {out / 'renou.json'}")
    return 0


def main(args) -> int:
    """Run the benchmark, print the table, write `<out>/caustics.json` and `caustics.png`."""
    import jax
    import jax.numpy as jnp

    from jaxcaustics import caustics, metrics

    quick = bool(getattr(args, "quick", False))
    out = Path(getattr(args, "out", None) or ".")
    out.mkdir(parents=True, exist_ok=True)
    ns, rs = (QUICK_N, QUICK_R) if quick else (SIZES_N, SIZES_R)
    photons = QUICK_PHOTONS if quick else PHOTONS
    ns = tuple(getattr(args, "sizes_n", None) or ns)
    rs = tuple(getattr(args, "sizes_r", None) or rs)
    photons = int(getattr(args, "photons", None) or photons)
    budget = QUICK_TIME_BUDGET_S if quick else TIME_BUDGET_S
    r_ref = max(rs)
    started = time.perf_counter()

    full = _suite(max(ns))
    names = tuple(getattr(args, "surfaces", None) or full)
    unknown = sorted(set(names) - set(full))
    if unknown:
        raise ValueError(f"surfaces must name surfaces of the suite {sorted(full)}, got {unknown}")
    suite = {name: full[name] for name in names}
    print(f"reference: {len(suite)} surfaces at R={r_ref}, {len(SEEDS)} seeds × {photons} photons/pixel", flush=True)
    ref = _reference(suite, r_ref, photons, out / "caustics_reference", n_fine=max(ns))
    ref_noise = {}
    for r in rs:
        f = r_ref // r
        ref_noise[r] = float(np.mean([
            np.linalg.norm(_box(nz, f)) / np.linalg.norm(_box(m, f) - 1) for m, nz in ref.values()
        ]))
    heights = {n: {name: jnp.asarray(s.sample(n), jnp.float32) for name, s in suite.items()} for n in ns}
    timed = {n: jnp.asarray(full["sines_fold"].sample(n), jnp.float32) for n in ns}

    rows = []
    methods = caustics.METHODS
    header = (f"{'method':>9} {'N':>4} {'R':>5} {'S':>3} {'f':>2} {'fwd ms':>8} {'grad×':>6} {'cmp fwd s':>9} "
              f"{'cmp grad s':>10} {'caustic err':>11} {'rel L2':>8} {'ref noise':>9}")
    print(header)
    for method in methods:
        for n in ns:
            for r in rs:
                s0 = caustics.default_samples(n, r, method)
                options = ((s0, True, 1),) if quick or n != 256 else ((s0, True, 1), (2 * s0, False, 1))
                if n <= REFINE_MAX_N and method != "points":  # the heights' cubic refinement
                    options += ((s0, False, 2),)
                for s, is_default, refine in options:
                    kw = dict(resolution=r, samples=s, method=method, refine=refine)
                    fwd = jax.jit(lambda h, kw=kw: caustics.floor_caustics(h, **kw))
                    h0 = timed[n]  # (the suite's folded standing waves, whatever `surfaces`)
                    c_fwd = _compile(fwd, h0)
                    t_fwd, reps = _timeit(fwd, h0, budget)
                    label = "refine=2" if refine > 1 else f"S={'default' if s == s0 else '2×default'}"
                    row = dict(method=method, n=n, r=r, samples=s, refine=refine, default=is_default,
                               option=f"{method} {label}",
                               time_s=t_fwd, reps=reps, compile_s=c_fwd)
                    if is_default or refine > 1:
                        grad = jax.jit(jax.grad(lambda h, kw=kw: jnp.sum(caustics.floor_caustics(h, **kw) ** 2)))
                        row["compile_grad_s"] = _compile(grad, h0)
                        t_grad, _ = _timeit(grad, h0, budget)
                        row["grad_s"] = t_grad
                        row["grad_multiple"] = t_grad / t_fwd
                    errs, rels, per = [], [], {}
                    for name, hn in heights[n].items():
                        a = np.asarray(fwd(hn), np.float64)
                        b, nz = ref[name]
                        b = _box(b, r_ref // r)
                        ce = float(metrics.caustic_error(a, b))
                        re = float(metrics.relative_error(a, b))
                        noise = float(np.linalg.norm(_box(nz, r_ref // r)) / np.linalg.norm(b - 1))
                        per[name] = dict(caustic_error=ce, relative_error=re, reference_noise=noise)
                        errs.append(ce)
                        rels.append(re)
                    row["caustic_error"] = float(np.mean(errs))
                    row["relative_error"] = float(np.mean(rels))
                    row["caustic_error_denoised"] = float(np.mean([
                        np.sqrt(max(p["caustic_error"] ** 2 - p["reference_noise"] ** 2, 0.0)) for p in per.values()
                    ]))
                    row["reference_noise"] = ref_noise[r]
                    row["per_surface"] = per
                    rows.append(row)
                    g = f"{row['grad_multiple']:6.2f}" if "grad_multiple" in row else f"{'':>6}"
                    cg = f"{row['compile_grad_s']:10.2f}" if "compile_grad_s" in row else f"{'':>10}"
                    print(f"{row['method']:>9} {n:4d} {r:5d} {s:3d} {refine:2d} {1e3 * t_fwd:8.2f} {g} {c_fwd:9.2f} {cg} "
                          f"{100 * row['caustic_error']:10.2f}% {100 * row['relative_error']:7.3f}% "
                          f"{100 * ref_noise[r]:8.2f}%", flush=True)

    front = _pareto([(r["time_s"], r["caustic_error"]) for r in rows])
    front_set = set(front)
    for i, row in enumerate(rows):
        row["pareto"] = i in front_set
        # Distance from the front: the time the fastest configuration at least as accurate
        # takes, relative to this one's (1 = on the front), and the error of the most
        # accurate configuration at most as slow, relative to this one's.
        faster = [rows[j]["time_s"] for j in front if rows[j]["caustic_error"] <= row["caustic_error"]]
        better = [rows[j]["caustic_error"] for j in front if rows[j]["time_s"] <= row["time_s"]]
        row["front_time_ratio"] = min(faster) / row["time_s"] if faster else 1.0
        row["front_error_ratio"] = min(better) / row["caustic_error"] if better else 1.0
    orders = _orders(rows, ns, rs)
    print("\nError order with N at fixed R (denoised caustic error, default samples; refine=2 too):")
    for o in orders:
        print(f"  {o['method']:>9} refine={o['refine']} R={o['r']:5d} N {o['n'][0]:4d}→{o['n'][1]:4d}: "
              f"smooth {o['smooth']:5.2f}"
              f"  suite {o['suite']:5.2f}")
    print("\nPareto front (time, caustic error):")
    for i in front:
        r = rows[i]
        print(f"  {r['option']:>24} N={r['n']:4d} R={r['r']:5d} S={r['samples']:2d}: "
              f"{1e3 * r['time_s']:8.2f} ms  {100 * r['caustic_error']:6.2f}%")
    print("\nDefault settings against the front (time ratio: the front's time at ≤ this error / "
          "this time; error ratio: the front's error at ≤ this time / this error):")
    for r in rows:
        if r["default"] and r["method"] == caustics.METHODS[0]:
            print(f"  N={r['n']:4d} R={r['r']:5d}: time ×{r['front_time_ratio']:.2f}, error ×{r['front_error_ratio']:.2f}"
                  f"{'  (on the front)' if r['pareto'] else ''}")
    renou = None if quick else _report_renou(renou_side_by_side())
    result = dict(
        quick=quick, sizes_n=list(ns), sizes_r=list(rs), renou=renou,
        reference=dict(resolution=r_ref, photons_per_pixel=photons, seeds=list(SEEDS),
                       noise_caustic_error_by_r={str(k): v for k, v in ref_noise.items()},
                       surfaces=sorted(suite)),
        device=str(jax.devices()[0]), dtype="float32", rows=rows, orders=orders,
        pareto=[dict(option=rows[i]["option"], n=rows[i]["n"], r=rows[i]["r"], samples=rows[i]["samples"])
                for i in front],
        wall_s=time.perf_counter() - started,
    )
    write_json(out / "caustics.json", result, indent=1)
    _plot(rows, out / "caustics.png")
    print(f"\nwrote {out / 'caustics.json'} and {out / 'caustics.png'} ({result['wall_s']:.0f} s)")
    return 0
