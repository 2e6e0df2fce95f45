"""`jaxcaustics fit`: fit droplets (JSON) or a freeform heightfield (image) to a target.

Registered in the `jaxcaustics.commands` entry-point group (`add_parser`); `main` runs it.
"""

from __future__ import annotations

import sys
from pathlib import Path

from jaxcaustics.files import check_output_dir, write_json
from jaxcaustics.options import check_distinct, integer, option, progress, real

MAX_SIZE = 46340  # N² cells stay below 2**31 (int32 indices)
FREEFORM_SIZE = 128  # --freeform's grid when --size is not given (drop fits take the target's)


PLOT_MODULES = ("matplotlib.figure", "matplotlib.backends.backend_agg", "matplotlib.colorbar")
"""What drawing `--plot` imports (~0.4 s of Python), imported in a background thread while
the fit's last stage runs."""


def _import_in_background(modules) -> None:
    """Import `modules` in a daemon thread; an import that fails there is simply done again,
    and raises, where it is needed. Started while the main thread waits in XLA (a stage's
    solve releases Python), so the two do not share the interpreter."""
    import importlib
    import threading

    def run():
        for name in modules:
            try:
                importlib.import_module(name)
            except Exception:  # noqa: BLE001 - retried (and reported) by the real import
                return

    threading.Thread(target=run, name="jaxcaustics-fit-imports", daemon=True).start()


def _after_first_stage(action):
    """A `fit_drops` callback that runs `action()` once, when the first stage has ended (the
    next one's solve then runs in XLA); `None` for no action."""
    if action is None:
        return None
    done = []

    def callback(info):
        if not done:
            done.append(True)
            action()

    return callback


def _check_json_path(path) -> Path:
    path = Path(path)
    if path.suffix.lower() != ".json":
        raise ValueError(f"must be a .json file for a drop fit, got {str(path)!r}")
    return check_output_dir(path)


def drop_count(text: str):
    """An `argparse` type for `--drops`: an integer >= 1, or `auto`."""
    if text.strip().lower() == "auto":
        return "auto"
    return integer(1)(text)


drop_count.__name__ = "drop count"


def add_drop_arguments(f) -> None:
    """The drop-fit options of `jaxcaustics fit`."""
    f.add_argument("--drops", type=drop_count, default=1,
                   help="number of droplets to fit, or 'auto' (add drops while each lowers the "
                        "coarse loss by at least 5 %% of flat water's loss)")
    f.add_argument("--no-fit-time", dest="fit_time", action="store_false",
                   help="pin every drop to step 0 (by default each drop's fall step is fitted)")
    f.add_argument("--fit-time", dest="fit_time", action="store_true",
                   help="fit each drop's fall step (the default)")
    f.add_argument("--success-error", type=real(0.0, lo_open=True), default=None,
                   help="caustic error below which a converged fit counts as successful "
                        "(default 0.1)")
    f.set_defaults(fit_time=True)


def run_drop_fit(args, target, resolution, size, say, after_first_stage=None):
    """Fit drops to the loaded `target` as the parsed arguments say (`after_first_stage()`,
    if given, is called once the first stage has ended); **returns** the fit and the JSON
    summary to write."""
    from inverse import SUCCESS_ERROR, fit_drops

    say(f"fit {args.target}: {args.drops} drops, {args.steps} steps, {size}² water, "
        f"{resolution}² map, {args.solver}, {args.starts} starts, fall times "
        f"{'fitted' if args.fit_time else 'pinned to step 0'}")
    threshold = SUCCESS_ERROR if args.success_error is None else args.success_error
    fit = fit_drops(target, args.drops, steps=args.steps, size=size, solver=args.solver,
                    starts=args.starts, seed=args.seed, fit_time=args.fit_time,
                    success_error=threshold, progress=not args.quiet, verbose=not args.quiet,
                    callback=_after_first_stage(after_first_stage))
    data = fit.to_json()
    data.update({"target": str(args.target), "size": size, "resolution": resolution,
                 "steps": args.steps, "drops_requested": args.drops})
    if args.drops == "auto":
        say(f"--drops auto chose {fit.theta.shape[0]} drops (coarse loss by count: "
            + ", ".join(f"{v:.3g}" for v in fit.count_losses) + ")")
    err = fit.caustic_error
    verdict = {"successful": "successful",
               "not_matched": f"NOT matched: converged, but caustic error >= {threshold:g}"}
    message = (f"{fit.theta.shape[0]} drops, loss {fit.loss:.3e}, caustic error "
               f"{100 * err:.1f} %, SSIM {fit.ssim:.3f}, PSNR {fit.psnr:.2f} dB, "
               f"{verdict.get(fit.result, fit.result)}, {fit.iterations} iterations, "
               f"{fit.wall_time:.1f} s")
    return fit, data, message


def add_parser(sub) -> None:
    """Register `jaxcaustics fit` on the subparsers `sub`."""
    f = sub.add_parser("fit", help="fit droplets or a heightfield to a target caustic image")
    f.add_argument("target", help="target image (PNG, EXR, ...)")
    f.add_argument("--steps", type=integer(0), default=200,
                   help="water steps before the caustics (default 200, as simulate)")
    f.add_argument("--size", type=integer(4, MAX_SIZE), default=None,
                   help="water grid N (default: the target image's size; --freeform: 128)")
    f.add_argument("--resolution", type=integer(4, MAX_SIZE), default=None, help="caustic map R (default N)")
    f.add_argument("--solver", default="levenberg-marquardt",
                   choices=("levenberg-marquardt", "gauss-newton", "bfgs"))
    f.add_argument("--starts", type=integer(1), default=4, help="random starts, batched with vmap")
    f.add_argument("--freeform", action="store_true", help="fit the heightfield itself")
    f.add_argument("--iterations", type=integer(1), default=None,
                   help="freeform: iterations per stage (default 1000 smooth, 200 adam)")
    f.add_argument("--method", choices=("smooth", "adam"), default="smooth",
                   help="freeform: Large Steps smoothing + transport start, or plain Adam")
    f.add_argument("--supersample", type=integer(1, 8), default=1,
                   help="freeform: heights per map pixel along each axis")
    f.add_argument("--height-bound", type=real(0, lo_open=True), default=None,
                   help="freeform: |h| bound, world units (default 0.6 smooth, 0.3 adam)")
    f.add_argument("--slope-bound", type=real(0, lo_open=True), default=None,
                   help="freeform: penalise slopes above this (dimensionless)")
    f.add_argument("--water-steps", type=integer(0), default=0,
                   help="freeform: fit the initial heights of a run of this many water steps")
    f.add_argument("--caustic", default=None,
                   help="freeform: predicted caustic image (default <out>_caustic.png)")
    add_drop_arguments(f)
    f.add_argument("--out", required=True, help="fit.json (drops) or heights.exr (freeform)")
    f.add_argument("--plot", default=None,
                   help="PNG: fitted caustic, target, convergence (freeform default <out>_fit.png)")
    f.add_argument("--seed", type=integer(0), default=0)
    f.add_argument("--quiet", action="store_true")
    f.set_defaults(func=main)


def main(args) -> int:
    """Run the fit described by the parsed `jaxcaustics fit` arguments; 0 on success.

    Every argument is checked (and the target read) before any fitting or writing; bad ones
    raise `ValueError` naming the option.
    """
    from jaxcaustics.image import caustics_to_image, check_writable, heights_to_image

    say = (lambda *a: None) if args.quiet else (lambda *a: print(*a, file=sys.stderr))
    with option("--out"):
        out = check_writable(args.out, 1) if args.freeform else _check_json_path(args.out)
    plot = None
    if args.plot is not None:
        with option("--plot"):
            plot = check_writable(args.plot)
            if plot.suffix.lower() != ".png":
                raise ValueError(f"must be a .png file, got {str(plot)!r}")
    caustic = None
    if args.freeform:
        with option("--caustic"):
            caustic = check_writable(args.caustic or out.with_name(out.stem + "_caustic.png"), 1)
        if plot is None:
            with option("--plot"):
                plot = check_writable(out.with_name(out.stem + "_fit.png"))
    elif args.caustic is not None:
        raise ValueError("--caustic is a freeform output: add --freeform")
    outputs = [("--out", out)] + ([("--plot", plot)] if plot else [])
    outputs += [("--caustic", caustic)] if caustic else []
    check_distinct(outputs, [("target", args.target)])
    if args.freeform and None not in (args.resolution, args.size) and args.resolution != args.size:
        raise ValueError("--freeform fits the heights on the map grid: --resolution must equal --size")
    if args.freeform and args.drops == "auto":
        raise ValueError("--drops auto is a drop fit's option, not --freeform's")

    import numpy as np

    import jaxcaustics as jc
    from inverse import fit_heightfield, load_target
    from inverse.plot import write_drop_summary, write_summary

    if args.freeform and args.size is None:
        args.size = FREEFORM_SIZE
    with option("target"):
        resolution = args.resolution if args.resolution is not None else args.size
        target = load_target(args.target, resolution)  # validates the image before any fitting
    resolution = target.shape[0]
    size = args.size if args.size is not None else resolution
    if args.freeform:
        n = args.supersample * resolution
        say(f"fit {args.target}: freeform {args.method}, {resolution}² map, {n}² heights"
            + (f", initial heights of a {args.water_steps}-step run" if args.water_steps else ""))
        bar = None

        def show(info):
            nonlocal bar
            if bar is None:
                bar = progress(info["total"], "fit", quiet=args.quiet)
            bar.update(info["done"] - bar.n)
            bar.set_postfix(stage=info["stage"], loss=f"{info['loss']:.3e}", refresh=False)

        _import_in_background(PLOT_MODULES)  # the freeform fit is one long XLA loop
        try:
            fit = fit_heightfield(target, iterations=args.iterations, method=args.method,
                                  supersample=args.supersample, height_bound=args.height_bound,
                                  slope_bound=args.slope_bound, water_steps=args.water_steps,
                                  seed=args.seed, progress=show)
        finally:
            if bar is not None:
                bar.close()
        h = fit.height if fit.initial_height is None else fit.initial_height
        with option("--out"):
            jc.write_image(out, heights_to_image(h, out))
        image = fit.image / fit.image.mean()
        with option("--caustic"):
            jc.write_image(caustic, caustics_to_image(image, caustic))
        what = "initial heights of the run" if fit.initial_height is not None else "heights"
        print(f"wrote {out} ({h.shape[0]}² {what}, max |h| = {np.abs(h).max():.4g}, max slope "
              f"{fit.max_slope:.3g}) and {caustic}; SSIM {fit.ssim:.3f}, PSNR {fit.psnr:.2f} dB, "
              f"{fit.iterations} iterations in {fit.wall_time:.1f} s (incl. compile)")
    else:
        warm = (lambda: _import_in_background(PLOT_MODULES)) if plot is not None else None
        fit, data, message = run_drop_fit(args, target, resolution, size, say, warm)
        with option("--out"):
            write_json(out, data)
        image = fit.image
        print(f"wrote {out}: {message}")
    if plot is not None:
        with option("--plot"):
            if args.freeform:
                write_summary(plot, image, fit.target, fit.history, fit.stage_ends)
            else:
                write_drop_summary(plot, fit)
        print(f"wrote {plot} (fitted caustic | target | convergence)")
    return 0

