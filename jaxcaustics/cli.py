"""The `jaxcaustics` command: `simulate`, `bench`, `fit`."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np


def _progress(done: int, total: int, started: float, label: str, enabled: bool) -> None:
    if not enabled:
        return
    width = 30
    filled = int(width * done / max(total, 1))
    elapsed = time.perf_counter() - started
    sys.stderr.write(
        f"\r{label} [{'#' * filled}{'.' * (width - filled)}] {done}/{total} {elapsed:6.1f}s"
    )
    if done >= total:
        sys.stderr.write("\n")
    sys.stderr.flush()


def _numbered(path: Path, index: int) -> Path:
    return path.with_name(f"{path.stem}_{index:04d}{path.suffix}")


def heights_to_image(height: np.ndarray, path: Path) -> np.ndarray:
    """EXR keeps heights in world units; integer formats map `[-m, m]` to `[0, 1]`."""
    if path.suffix.lower() == ".exr":
        return height
    m = float(np.max(np.abs(height))) or 1.0
    return 0.5 + 0.5 * height / m


def caustics_to_image(irradiance: np.ndarray, path: Path) -> np.ndarray:
    """EXR keeps relative irradiance; integer formats show `[0, 2]` (flat water = mid grey)."""
    if path.suffix.lower() == ".exr":
        return irradiance
    return irradiance / 2.0


def cmd_simulate(args) -> int:
    import jax.numpy as jnp

    import jaxcaustics as jc
    from jaxcaustics.image import check_writable
    from jaxcaustics.scenes import default_drops

    out = check_writable(args.out)
    caustics_out = check_writable(args.caustics) if args.caustics else None
    if args.size < 2:
        raise ValueError(f"--size must be >= 2, got {args.size}")
    if args.steps < 0:
        raise ValueError(f"--steps must be >= 0, got {args.steps}")
    if args.save_every is not None and args.save_every < 1:
        raise ValueError(f"--save-every must be >= 1, got {args.save_every}")
    params = jc.WaterParams(args.coupling, args.attenuation, args.boundary)
    drops = default_drops(args.drops, args.seed, args.steps)
    state = jc.rest_state(args.size)
    resolution = args.resolution or args.size

    def caustic_map(height):
        return np.asarray(jc.floor_caustics(jnp.asarray(height), depth=args.depth,
                                            resolution=resolution))

    chunk = args.save_every or max(1, args.steps // 50)
    done, frame, started = 0, 0, time.perf_counter()
    show = not args.quiet
    _progress(0, args.steps, started, "simulate", show)
    while done < args.steps:
        n = min(chunk, args.steps - done)
        state = jc.simulate(state, params, n, drops=drops, start=done)
        done += n
        if args.save_every and n == args.save_every:
            frame += 1
            h = np.asarray(state.height)
            jc.write_image(_numbered(out, frame), heights_to_image(h, out))
            if caustics_out:
                jc.write_image(_numbered(caustics_out, frame),
                               caustics_to_image(caustic_map(h), caustics_out))
        _progress(done, args.steps, started, "simulate", show)
    h = np.asarray(state.height)
    jc.write_image(out, heights_to_image(h, out))
    print(f"wrote {out} ({args.size}² heights, {args.steps} steps, {args.drops} drops, "
          f"max |h| = {np.max(np.abs(h)):.4g})")
    if caustics_out:
        jc.write_image(caustics_out, caustics_to_image(caustic_map(h), caustics_out))
        print(f"wrote {caustics_out} ({resolution}² floor caustics at depth {args.depth})")
    return 0


def cmd_bench(args) -> int:
    if args.what == "water":
        from jaxcaustics.benchmarks import water as bench
    elif args.what == "caustics":
        from jaxcaustics.benchmarks import caustics as bench
    else:
        from inverse import bench  # lazily: jaxcaustics itself never imports inverse
    return bench.main(args)


def cmd_fit(args) -> int:
    from inverse import cli as fit_cli  # lazily

    return fit_cli.main(args)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="jaxcaustics",
        description="Differentiable water simulation and caustics in JAX.",
    )
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("simulate", help="simulate the default pool with droplets")
    s.add_argument("--size", type=int, default=256, help="water grid N (N×N), default 256")
    s.add_argument("--steps", type=int, default=200, help="number of updates, default 200")
    s.add_argument("--drops", type=int, default=3, help="number of droplets, default 3")
    s.add_argument("--seed", type=int, default=None, help="random drop placement (default: fixed)")
    s.add_argument("--coupling", type=float, default=0.5, help="k, default 0.5 (the paper)")
    s.add_argument("--attenuation", type=float, default=0.995, help="λ, default 0.995")
    s.add_argument("--boundary", choices=("reflect", "periodic"), default="reflect")
    s.add_argument("--out", default="heights.png", help="heightfield image (.png/.exr)")
    s.add_argument("--caustics", default=None, help="also write the floor caustic map here")
    s.add_argument("--resolution", type=int, default=None, help="caustic map R (default N)")
    s.add_argument("--depth", type=float, default=1.0, help="pool depth, default 1")
    s.add_argument("--save-every", type=int, default=None,
                   help="also write numbered frames every K steps (an animation)")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.set_defaults(func=cmd_simulate)

    b = sub.add_parser("bench", help="benchmarks: run time, error, ratios to baselines")
    b.add_argument("what", choices=("water", "caustics", "inverse"))
    b.add_argument("--quick", action="store_true", help="small sizes, few repeats (smoke run)")
    b.add_argument("--out", default="bench", help="folder for JSON/PNG results")
    b.set_defaults(func=cmd_bench)

    f = sub.add_parser("fit", help="fit droplets or a heightfield to a target caustic image")
    f.add_argument("target", help="target image (PNG, EXR, ...)")
    f.add_argument("--drops", type=int, default=1, help="number of droplets to fit")
    f.add_argument("--steps", type=int, default=60, help="water steps before the caustics")
    f.add_argument("--size", type=int, default=128, help="water grid N")
    f.add_argument("--resolution", type=int, default=None, help="caustic map R (default N)")
    f.add_argument("--solver", default="levenberg-marquardt",
                   choices=("levenberg-marquardt", "gauss-newton", "bfgs"))
    f.add_argument("--starts", type=int, default=4, help="random starts, batched with vmap")
    f.add_argument("--freeform", action="store_true", help="fit the heightfield itself")
    f.add_argument("--iterations", type=int, default=200, help="freeform: iterations per stage")
    f.add_argument("--fit-time", action="store_true",
                   help="also fit each drop's fall step (smooth relaxation)")
    f.add_argument("--out", required=True, help="fit.json (drops) or heights.exr (freeform)")
    f.add_argument("--plot", default=None, help="PNG: fitted caustic, target, convergence")
    f.add_argument("--seed", type=int, default=0)
    f.add_argument("--quiet", action="store_true")
    f.set_defaults(func=cmd_fit)
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, TypeError) as e:
        print(f"jaxcaustics {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
