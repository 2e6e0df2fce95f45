"""`jaxcaustics fit`: fit droplets (JSON) or a freeform heightfield (image) to a target."""

from __future__ import annotations

import sys
from pathlib import Path

from jaxcaustics.files import check_output_dir, write_json


def _check_json_path(path) -> Path:
    path = Path(path)
    if path.suffix.lower() != ".json":
        raise ValueError(f"--out must be a .json file for a drop fit, got {str(path)!r}")
    return check_output_dir(path)


def main(args) -> int:
    """Run the fit described by the parsed `jaxcaustics fit` arguments; 0 on success.

    Bad arguments raise `ValueError` before any work (the command exits with status 2).
    """
    from jaxcaustics.image import check_writable

    say = (lambda *a: None) if args.quiet else (lambda *a: print(*a, file=sys.stderr))
    if args.freeform:
        out = check_writable(args.out)
    else:
        out = _check_json_path(args.out)
    plot = check_writable(args.plot) if args.plot else None
    if plot is not None and plot.suffix.lower() != ".png":
        raise ValueError(f"--plot must be a .png file, got {str(plot)!r}")
    if args.size < 4:
        raise ValueError(f"--size must be >= 4, got {args.size}")
    if args.resolution is not None and args.resolution < 4:
        raise ValueError(f"--resolution must be >= 4, got {args.resolution}")
    if args.drops < 0:
        raise ValueError(f"--drops must be >= 0, got {args.drops}")
    if args.steps < 0:
        raise ValueError(f"--steps must be >= 0, got {args.steps}")
    if args.starts < 1:
        raise ValueError(f"--starts must be >= 1, got {args.starts}")
    if args.iterations < 1:
        raise ValueError(f"--iterations must be >= 1, got {args.iterations}")

    import numpy as np

    import jaxcaustics as jc
    from inverse import fit_drops, fit_heightfield, load_target
    from inverse.plot import summary_image

    resolution = args.resolution or args.size
    target = load_target(args.target, resolution)  # validates the image before any fitting
    if args.freeform:
        if resolution != args.size:
            raise ValueError("--freeform fits the heights on the map grid: --resolution must equal --size")
        say(f"fit {args.target}: freeform {resolution}² heightfield")
        fit = fit_heightfield(target, iterations=args.iterations, verbose=not args.quiet)
        h = fit.height
        from jaxcaustics.cli import heights_to_image

        jc.write_image(out, heights_to_image(h, out))
        image = fit.image / fit.image.mean()
        print(f"wrote {out} ({h.shape[0]}² heights, max |h| = {np.abs(h).max():.4g}); "
              f"SSIM {fit.ssim:.3f}, PSNR {fit.psnr:.2f} dB, {fit.iterations} iterations, "
              f"{1e3 * fit.seconds_per_iteration[-1]:.1f} ms/iteration at {h.shape[0]}² (incl. compile)")
    else:
        say(f"fit {args.target}: {args.drops} drops, {args.steps} steps, {args.size}² water, "
            f"{resolution}² map, {args.solver}, {args.starts} starts")
        fit = fit_drops(target, args.drops, steps=args.steps, size=args.size,
                        solver=args.solver, starts=args.starts, seed=args.seed,
                        fit_time=args.fit_time, verbose=not args.quiet)
        data = fit.to_json()
        data.update({"target": str(args.target), "size": args.size, "resolution": resolution,
                     "steps": args.steps})
        write_json(out, data)
        image = fit.image
        print(f"wrote {out}: {args.drops} drops, loss {fit.loss:.3e}, SSIM {fit.ssim:.3f}, "
              f"PSNR {fit.psnr:.2f} dB, {fit.result}, {fit.iterations} iterations, "
              f"{fit.wall_time:.1f} s")
    if plot is not None:
        jc.write_image(plot, summary_image(image, fit.target, fit.history, fit.stage_ends))
        print(f"wrote {plot} (fitted caustic | target | convergence)")
    return 0
