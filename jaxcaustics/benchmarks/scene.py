"""`jaxcaustics bench scene`: per-frame cost and accuracy of scene caustic maps.

On the default scene (the paper's pool and ball, sun from an angle) with `N²` water and
`R²` light maps (256/256; `--quick` 64/64), float32, 2 CPU cores here:

- least time per frame after jit (compile apart; round-robin, see `_timeit_together`) of `scene.caustic_map` — exact
  intersection; the march against a precomputed environment map, the paper's fixed 50 steps
  and the refined coarse-steps + secant march; the march rebuilding its environment map every
  frame — beside the flat-floor path `floor_caustics` and `caustic_map` on the bare pool
  (same sun), and the one-off `environment_map`;
- the reverse-mode gradient (heights, of `sum(maps²)`) of the exact path, as a multiple of
  its forward time;
- errors against the exact photon tracer `scene.caustic_map_reference` (analytic standing
  waves traced exactly; the fast paths see them sampled at the N cell centres), per
  receiver: the caustic error `‖a − b‖/‖b − 1‖` over the texels that flat water lights on that
  receiver, and the plain `‖a − b‖/‖b‖` over the whole map; the reference is traced with two
  seeds, their mean is the reference and half their difference its noise (reported);
- steps against error for the march: naive (fixed steps, no refinement) and refined
  (`steps`, `refine`), error against the exact-intersection map (all receivers).

Writes `<out>/scene.json`; prints the tables. `main(args)` reads `args.quick` and `args.out`
(the `jaxcaustics bench` parser's); the `scene` choice is registered in `jaxcaustics.cli`.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from jaxcaustics.files import write_json

SIZE, QUICK_SIZE = 256, 64
PHOTONS, QUICK_PHOTONS = 16, 16
BUDGET_S, QUICK_BUDGET_S = 1.5, 0.3
COMPARE = 4
"""Box-downsampling factor of the maps compared with the photon reference."""
NAIVE_STEPS = (8, 16, 50, 100)
REFINED = ((2, 1), (4, 2), (6, 2), (8, 1), (8, 2), (8, 4), (16, 4))
NAIVE_REFERENCE = 50
"""The paper's march: the refined marches are compared with it at equal error."""


def _timeit(fn, budget, min_reps=3, max_reps=30):
    fn()  # compile / warm
    times = []
    start = time.perf_counter()
    while len(times) < max_reps and (len(times) < min_reps or time.perf_counter() - start < budget):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def _timeit_together(fns: dict, budget, min_reps=5, max_reps=40):
    """Least wall time of each callable (as diffrax's benchmarks: the least disturbed run on a
    shared, loaded machine), timed round-robin (one call of each per round) so that a
    machine whose speed drifts slows them all alike; compile (first call) apart."""
    for fn in fns.values():
        fn()
    times = {k: [] for k in fns}
    start = time.perf_counter()
    rounds = 0
    while rounds < max_reps and (rounds < min_reps or time.perf_counter() - start < budget * len(fns)):
        for k, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            times[k].append(time.perf_counter() - t0)
        rounds += 1
    return {k: min(v) for k, v in times.items()}


def _ready(x):
    import jax

    return jax.block_until_ready(x)


def main(args) -> int:
    import jax
    import jax.numpy as jnp

    from jaxcaustics import caustics as floor
    from jaxcaustics.scene import Scene, default_scene
    from jaxcaustics.scene.caustic_map import _caustic_map_jit
    from jaxcaustics.scene.environment import _environment_jit
    from jaxcaustics.scene.reference import caustic_map_reference
    from jaxcaustics.analytic import PoolModes

    quick = bool(getattr(args, "quick", False))
    out = Path(getattr(args, "out", "bench"))
    n = r = QUICK_SIZE if quick else SIZE
    budget = QUICK_BUDGET_S if quick else BUDGET_S
    dtype = jnp.float32
    scene = default_scene()
    pool = Scene(light_dir=scene.light_dir)
    surface = PoolModes([0.02, 0.015, 0.01], [(3, 2), (5, 4), (7, 3)])
    h = surface.sample(n, dtype)
    light = jnp.asarray(scene.light_dir, dtype)
    ior = jnp.asarray(1.333, dtype)
    to32 = lambda tree: jax.tree.map(lambda a: a.astype(dtype) if jnp.issubdtype(a.dtype, jnp.floating) else a, tree)  # noqa: E731
    scene, pool = to32(scene), to32(pool)
    env = _ready(_environment_jit(scene, light, ior, resolution=r))

    def run(sc, method="exact", environment=None, steps=8, refine=2, height=h):
        return _caustic_map_jit(height, sc, light, ior, environment, resolution=r, fresnel=True,
                                method=method, steps=steps, refine=refine)[0]

    rows = _timeit_together({
        "floor_caustics (flat floor)": lambda: _ready(floor._floor_caustics_jit(
            h, jnp.asarray(1.0, dtype), ior, light, resolution=r, samples=1, fresnel=True, method="box")),
        "caustic_map exact, bare pool": lambda: _ready(run(pool)),
        "caustic_map exact, default scene": lambda: _ready(run(scene)),
    }, budget)
    # Apart: a call right after a much heavier one measured up to 1.5x slower here.
    rows |= _timeit_together({
        f"march naive {NAIVE_REFERENCE} steps (env reused)": lambda: _ready(run(scene, "march", env, NAIVE_REFERENCE, 0)),
        "march refined 8+2 (env reused)": lambda: _ready(run(scene, "march", env, 8, 2)),
        "march refined 2+1 (env reused)": lambda: _ready(run(scene, "march", env, 2, 1)),
        "march refined 8+2, env every frame": lambda: _ready(run(scene, "march", None, 8, 2)),
        "environment_map (once)": lambda: _ready(_environment_jit(scene, light, ior, resolution=r)),
    }, budget)
    t_floor = rows["floor_caustics (flat floor)"]
    grad = jax.jit(jax.grad(lambda hh: jnp.sum(run(scene, height=hh) ** 2)))
    t_grad = _timeit(lambda: _ready(grad(h)), budget)
    rows["gradient of exact (reverse, heights)"] = t_grad

    print(f"scene caustics: N = R = {n}, float32, default scene ({scene.n_receivers} receivers)")
    print(f"{'path':44s} {'ms/frame':>9s} {'× floor':>8s}")
    for name, t in rows.items():
        print(f"{name:44s} {1e3 * t:9.2f} {t / t_floor:8.2f}")

    # Accuracy against the photon tracer (float64 when enabled, else float32).
    maps = {
        "exact": run(scene),
        "march naive 50": run(scene, "march", env, 50, 0),
        "march refined 8+2": run(scene, "march", env, 8, 2),
        "march refined 2+1": run(scene, "march", env, 2, 1),
    }
    photons = QUICK_PHOTONS if quick else PHOTONS
    refs = [np.asarray(caustic_map_reference(surface, default_scene(), resolution=r, photons_per_pixel=photons, seed=s))
            for s in (0, 1)]
    # Compared box-downsampled by COMPARE (a texel is a mean irradiance: exact), so that the
    # reference's photon noise stays below the errors measured.
    down = lambda a: np.asarray(a).reshape(a.shape[0], r // COMPARE, COMPARE, r // COMPARE, COMPARE).mean(axis=(2, 4))  # noqa: E731
    ref = down(0.5 * (refs[0] + refs[1]))
    noise = down(0.5 * (refs[0] - refs[1]))
    lit = down(np.asarray(run(scene, height=jnp.zeros_like(h))) > 0.999) == 1.0
    maps = {k: down(np.asarray(v)) for k, v in maps.items()}
    names = default_scene().receiver_names()
    errors = {}
    print(f"\nerror vs photon reference ({photons} photons/texel, 2 seeds; maps compared at {r // COMPARE}², "
          "box-downsampled), per receiver: caustic error on lit texels / plain")
    print(f"{'path':22s} " + " ".join(f"{nm:>17s}" for nm in names))
    for label, m in [*maps.items(), ("(reference noise)", None)]:
        per = {}
        for k, nm in enumerate(names):
            mask = lit[k]
            if not mask.any():
                continue
            mod = np.linalg.norm(ref[k][mask] - 1.0)
            if m is None:
                per[nm] = (float(np.linalg.norm(noise[k][mask]) / mod), float(np.linalg.norm(noise[k]) / np.linalg.norm(ref[k])))
            else:
                a = m[k]
                per[nm] = (float(np.linalg.norm(a[mask] - ref[k][mask]) / mod), float(np.linalg.norm(a - ref[k]) / np.linalg.norm(ref[k])))
        errors[label] = per
        print(f"{label:22s} " + " ".join(f"{per[nm][0]:8.3%}/{per[nm][1]:7.3%}" if nm in per else f"{'-':>17s}" for nm in names))

    # The flat-floor path's own error on the same waves and sun (bare pool: its floor map is
    # floor_caustics shifted by the chart), for "at equal error".
    pool_refs = [np.asarray(caustic_map_reference(surface, Scene(light_dir=default_scene().light_dir), resolution=r,
                                                  photons_per_pixel=photons, seed=s)) for s in (0, 1)]
    pool_ref = down(0.5 * (pool_refs[0] + pool_refs[1]))[0]
    pool_fast = down(np.asarray(run(pool)))[0]
    pool_lit = down(np.asarray(run(pool, height=jnp.zeros_like(h))) > 0.999)[0] == 1.0
    pool_err = float(np.linalg.norm(pool_fast[pool_lit] - pool_ref[pool_lit]) / np.linalg.norm(pool_ref[pool_lit] - 1.0))
    errors["bare pool exact (= floor_caustics), floor"] = pool_err
    print(f"bare pool, exact (floor_caustics' floor): caustic error on lit floor texels {pool_err:.3%}")

    # Steps against error for the march (against exact intersection, all receivers).
    exact = np.asarray(run(scene))
    denom = np.linalg.norm(exact - 1.0)
    steps_rows = []
    env_fine = _ready(_environment_jit(scene, light, ior, resolution=4 * r))
    print("\nmarch: steps vs error against exact intersection (‖a − b‖/‖b − 1‖ over all maps)")
    print(f"{'march':18s} {'samples':>8s} {'env R':>6s} {'error':>9s} {'ms':>8s}")
    for e, er in ((env, r), (env_fine, 4 * r)):
        for steps, refine in [(s, 0) for s in NAIVE_STEPS] + list(REFINED):
            m = np.asarray(run(scene, "march", e, steps, refine))
            t = _timeit(lambda: _ready(run(scene, "march", e, steps, refine)), budget / 3, min_reps=2, max_reps=10)
            err = float(np.linalg.norm(m - exact) / denom)
            label = f"naive {steps}" if refine == 0 else f"refined {steps}+{refine}"
            steps_rows.append(dict(march=label, samples=steps + refine, env_resolution=er, error=err, ms=1e3 * t))
            print(f"{label:18s} {steps + refine:8d} {er:6d} {err:9.3%} {1e3 * t:8.2f}")
    # Fewest samples of a refined march at the naive 50-step march's error or below.
    equal = {}
    for er in (r, 4 * r):
        naive = next(row for row in steps_rows if row["env_resolution"] == er and row["march"] == f"naive {NAIVE_REFERENCE}")
        ok = [row for row in steps_rows if row["env_resolution"] == er and row["march"].startswith("refined")
              and row["error"] <= naive["error"]]
        best = min(ok, key=lambda row: row["samples"]) if ok else None
        equal[str(er)] = dict(naive_error=naive["error"], refined=best and best["march"],
                              refined_error=best and best["error"],
                              fewer=best and NAIVE_REFERENCE / best["samples"])
        if best:
            print(f"env R {er}: {best['march']} ({best['samples']} samples, {best['error']:.3%}) at or below "
                  f"naive {NAIVE_REFERENCE} ({naive['error']:.3%}): {NAIVE_REFERENCE / best['samples']:.1f}x fewer samples")
        else:
            print(f"env R {er}: no refined march at or below naive {NAIVE_REFERENCE} ({naive['error']:.3%})")

    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "scene.json", dict(size=n, resolution=r, dtype="float32", times_s=rows,
                                        errors_vs_reference=errors, march_steps=steps_rows,
                                        march_equal_error=equal,
                                        general_over_floor=rows["caustic_map exact, default scene"] / t_floor,
                                        photons_per_pixel=photons, compare_downsample=COMPARE))
    print(f"\nwrote {out / 'scene.json'}")
    return 0
