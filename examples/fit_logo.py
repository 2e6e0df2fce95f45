"""Shape the water so that its caustic draws a logo (a ring and a bar; about 30 s on 2 cores).

    python examples/fit_logo.py [out]

`inverse.fit_heightfield` optimises the 96² heightfield directly (coarse-to-fine 24² → 48² →
96², Adam, heights bounded by ±0.3), then writes `logo.png` (the target), `heights.exr` (world
units), `caustic.png` and `fit.png` (fitted caustic | target | convergence) to the output
folder (default `./out`).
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
    target = inv.logo_target(96)
    jc.write_image(out / "logo.png", target / target.max())
    fit = inv.fit_heightfield(target, iterations=200, verbose=True)
    image = fit.image / fit.image.mean()
    print(f"{fit.iterations} iterations in {fit.wall_time:.1f} s; SSIM {fit.ssim:.3f}, "
          f"PSNR {fit.psnr:.1f} dB, max |h| = {np.abs(fit.height).max():.3f}")
    jc.write_image(out / "heights.exr", fit.height.astype(np.float32))
    jc.write_image(out / "caustic.png", image / target.max())
    write_summary(out / "fit.png", image, target, fit.history, fit.stage_ends)
    print(f"wrote {out / 'logo.png'}, {out / 'heights.exr'}, {out / 'caustic.png'}, {out / 'fit.png'}")


if __name__ == "__main__":
    main(*sys.argv[1:2])
