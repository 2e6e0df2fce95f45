"""Recover three droplets from the caustic they throw (about 30 s on 2 cores).

    python examples/fit_drops.py [out]

Makes a synthetic target from known drops (96² water, 45 updates, floor at depth 1), fits
three drops with Gauss–Newton from the matched-filter start (`inverse.fit_drops`), prints
the recovered drops beside the true ones, and writes `target.png`, `fit.json` and `fit.png`
(fitted caustic | target | convergence) to the output folder (default `./out`).
"""

import sys
from pathlib import Path

import numpy as np

import inverse as inv
import jaxcaustics as jc
from inverse.plot import write_summary
from jaxcaustics.files import write_json


def main(out="out"):
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    n, steps = 96, 45
    true = np.array([[0.35, -0.3, 0.12, 0.03], [-0.4, 0.25, 0.1, -0.025], [0.1, 0.45, 0.16, 0.02]])
    target = inv.synthetic_target(true, n, steps)
    jc.write_image(out / "target.png", target / 2)  # flat water = mid grey
    fit = inv.fit_drops(target, 3, steps=steps, solver="gauss-newton", verbose=True)
    print(f"{fit.result} after {fit.iterations} iterations, {fit.wall_time:.1f} s; "
          f"loss {fit.loss:.2e}, SSIM {fit.ssim:.4f}, PSNR {fit.psnr:.1f} dB")
    print("   x       z       radius  strength   (true)")
    for row in fit.theta[np.lexsort((fit.theta[:, 1], fit.theta[:, 0]))]:
        j = np.argmin(np.linalg.norm(true[:, :2] - row[:2], axis=1))
        print("  " + "  ".join(f"{v:+.4f}" for v in row) + "   (" +
              " ".join(f"{v:+.3f}" for v in true[j]) + ")")
    write_json(out / "fit.json", fit.to_json())
    write_summary(out / "fit.png", fit.image, fit.target, fit.history, fit.stage_ends)
    print(f"wrote {out / 'target.png'}, {out / 'fit.json'}, {out / 'fit.png'}")


if __name__ == "__main__":
    main(*sys.argv[1:2])
