"""Recover three droplets, and when they fell, from the caustic they throw.

    python examples/fit_drops.py [out]

Makes a synthetic target from known drops falling at different updates (128² water, 80
updates, floor at depth 1), fits three drops with the defaults (`inverse.fit_drops`: starts
from the target's caustic rings, fall times fitted, coarse-to-fine in space and time), prints
the recovered drops beside the true ones, and writes `target.png`, `fit.json` and `fit.png`
(fitted caustic | target | convergence with its stages) to the output folder (default
`./out`). JAX's persistent compilation cache is on (`jaxcaustics.compile_cache`): a second
run skips compiling; `JAXCAUSTICS_NO_COMPILE_CACHE=1` opts out.
"""

import sys
from pathlib import Path

import numpy as np

import inverse as inv
import jaxcaustics as jc
from inverse.plot import write_drop_summary
from jaxcaustics.compile_cache import enable_compile_cache
from jaxcaustics.files import write_json
from jaxcaustics.host_memory import keep_freed_memory


def main(out="out"):
    enable_compile_cache()
    keep_freed_memory()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    n, steps = 128, 80
    true = jc.Drops([[0.35, -0.3], [-0.4, 0.25], [0.1, 0.45]], [0.12, 0.1, 0.14],
                    [0.03, -0.025, 0.02], [0, 12, 30])
    target = inv.synthetic_target(true, n, steps)
    jc.write_image(out / "target.png", np.clip(target / 2, 0, 1))  # flat water = mid grey
    fit = inv.fit_drops(target, 3, steps=steps, verbose=True, progress=True)
    print(f"{fit.result} after {fit.iterations} iterations, {fit.wall_time:.1f} s; "
          f"loss {fit.loss:.2e}, caustic error {100 * fit.caustic_error:.1f} %, "
          f"SSIM {fit.ssim:.4f}")
    rows = np.column_stack([np.asarray(true.center), np.asarray(true.radius),
                            np.asarray(true.strength), np.asarray(true.step, np.float64)])
    print("   x       z       radius  strength  fall step   (true)")
    for row in fit.theta[np.lexsort((fit.theta[:, 1], fit.theta[:, 0]))]:
        j = np.argmin(np.linalg.norm(rows[:, :2] - row[:2], axis=1))
        print("  " + "  ".join(f"{v:+.4f}" for v in row[:4]) + f"  {row[4]:6.1f}     (" +
              " ".join(f"{v:+.3f}" for v in rows[j, :4]) + f" {rows[j, 4]:.0f})")
    write_json(out / "fit.json", fit.to_json())
    write_drop_summary(out / "fit.png", fit)
    print(f"wrote {out / 'target.png'}, {out / 'fit.json'}, {out / 'fit.png'}")


if __name__ == "__main__":
    main(*sys.argv[1:2])
