"""Shape the water so that its caustic draws a logo (a ring and a bar; SSIM ≈ 0.92 at 128²).

    python examples/fit_logo.py [out]

`inverse.fit_heightfield` with its defaults: the Poisson transport start (heights that carry
uniform light onto the logo), then 1000 steps of Large Steps' smoothed Adam on the 128²
heightfield (heights bounded by ±0.6, the pool 1 deep). It writes `logo.png` (the target),
`heights.exr` (world units), `caustic.png` and `fit.png` (fitted caustic | target |
convergence) to the output folder (default `./out`). Most of its time is compiling.
"""

import sys
from pathlib import Path

import numpy as np

import inverse as inv
import jaxcaustics as jc
from inverse.plot import write_summary


def main(out="out"):
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    target = inv.logo_target(128)
    jc.write_image(out / "logo.png", target / target.max())
    fit = inv.fit_heightfield(target, verbose=True)
    image = fit.image / fit.image.mean()
    print(f"{fit.iterations} iterations in {fit.wall_time:.1f} s; SSIM {fit.ssim:.3f}, "
          f"PSNR {fit.psnr:.1f} dB, max |h| = {fit.max_height:.3f}, max slope {fit.max_slope:.2f}")
    jc.write_image(out / "heights.exr", fit.height.astype(np.float32))
    jc.write_image(out / "caustic.png", image / target.max())
    write_summary(out / "fit.png", image, target, fit.history, fit.stage_ends)
    print(f"wrote {out / 'logo.png'}, {out / 'heights.exr'}, {out / 'caustic.png'}, {out / 'fit.png'}")


if __name__ == "__main__":
    main(*sys.argv[1:2])
