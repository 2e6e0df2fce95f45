"""`jaxcaustics render`: simulate droplets in a scene and render the pool, a frame or an animation.

Registered in the `jaxcaustics.commands` entry-point group (`add_parser`). Every option is
checked, every output path validated (writable, distinct), before any simulation or rendering.
"""

from __future__ import annotations

from pathlib import Path

from jaxcaustics.options import check_distinct, integer, option, progress, real

ANIMATIONS = (".gif",)


def frame_paths(out: str, frames: int) -> list[Path]:
    """The image paths of `frames` frames: `out` itself for one frame; for more, `out % k` when
    it holds a printf pattern (`frames/%04d.png`), else `out` numbered (`pool_0001.png`)."""
    if frames == 1 and "%" not in out:
        return [Path(out)]
    if "%" in out:
        try:
            return [Path(out % k) for k in range(1, frames + 1)]
        except (TypeError, ValueError):
            raise ValueError(f"--out pattern {out!r} must hold one integer field such as %04d") from None
    p = Path(out)
    return [p.with_name(f"{p.stem}_{k:04d}{p.suffix}") for k in range(1, frames + 1)]


def _gif_bytes(images, fps: float) -> bytes:
    """An animated GIF (Pillow) of display-referred `(H, W, 3)` images in [0, 1]."""
    import io

    import numpy as np
    from PIL import Image

    frames = [Image.fromarray(np.round(255 * np.clip(im, 0, 1)).astype(np.uint8)) for im in images]
    buf = io.BytesIO()
    frames[0].save(buf, format="GIF", save_all=True, append_images=frames[1:],
                   duration=round(1000 / fps), loop=0)
    return buf.getvalue()


def main(args) -> int:
    """Run `jaxcaustics render` with the parsed arguments; 0 on success."""
    import numpy as np

    import jaxcaustics as jc
    from jaxcaustics.drops import default_drops
    from jaxcaustics.files import write_bytes
    from jaxcaustics.image import check_writable
    from jaxcaustics.scene import preset

    from .frame import Renderer, default_camera
    from .output import image_for

    with option("--scene"):
        scene = preset(args.scene)
    paths = frame_paths(args.out, args.frames)
    for p in paths:
        with option("--out"):
            if p.suffix.lower() in ANIMATIONS:
                raise ValueError(f"frames are images (.png, .exr, ...); give an animation with --gif, got {str(p)!r}")
            check_writable(p, 3)
    outputs = [("--out" if len(paths) == 1 else f"--out frame {k + 1}", p) for k, p in enumerate(paths)]
    if args.gif is not None:
        with option("--gif"):
            gif = Path(args.gif)
            if gif.suffix.lower() != ".gif":
                raise ValueError(f"must be a .gif file, got {args.gif!r}")
            check_writable(gif.with_suffix(".png"), 3)  # the folder (GIF itself: Pillow)
        outputs.append(("--gif", gif))
    check_distinct(outputs)
    width, height = args.size
    with option("--view"):
        camera = default_camera(args.view, width, height)
    with option("--scene/--view"):
        renderer = Renderer(scene, camera, view=args.view, chromatic=not args.no_chromatic,
                            caustic_resolution=args.caustic_resolution or args.water,
                            refraction=args.refraction)
    with option("--drops"):
        drops = default_drops(args.drops, args.seed, args.steps)
    params = jc.WaterParams()
    state = jc.rest_state(args.water)
    done, shown = 0, []
    total = args.steps + (args.frames - 1) * args.every
    with progress(total + args.frames, "render", quiet=args.quiet) as bar:
        for k, path in enumerate(paths):
            target = args.steps + k * args.every
            state = jc.simulate(state, params, target - done, drops=drops, start=done)
            bar.update(target - done)
            done = target
            with option("--scene"):
                rgb = np.asarray(renderer(state.height))
            with option("--out"):
                jc.write_image(path, image_for(path, rgb, args.exposure))
            if args.gif is not None:
                shown.append(image_for("x.png", rgb, args.exposure))
            bar.update(1)
    if args.gif is not None:
        with option("--gif"):
            write_bytes(args.gif, _gif_bytes(shown, args.fps))
    plan = renderer.last_plan
    print(f"wrote {paths[0] if len(paths) == 1 else f'{paths[0]} … {paths[-1]}'}"
          f"{f' and {args.gif}' if args.gif else ''}: {args.scene} from {args.view}, {width}×{height}, "
          f"{args.water}² water after {args.steps} steps; passes: {', '.join(plan.passes)}")
    return 0


def add_parser(sub) -> None:
    """Register `jaxcaustics render` on the subparsers `sub`."""
    from jaxcaustics.scene.presets import PRESETS

    r = sub.add_parser("render", help="render the pool with its caustics (an image or an animation)")
    r.add_argument("--scene", default="pool", help=f"one of {', '.join(PRESETS)} (default pool)")
    r.add_argument("--view", choices=("above", "below"), default="above", help="camera above or below the water")
    r.add_argument("--size", type=integer(8, 4096), nargs=2, metavar=("W", "H"), default=(512, 512),
                   help="image size in pixels, default 512 512")
    r.add_argument("--water", type=integer(8, 2048), default=256, help="water grid N, default 256")
    r.add_argument("--caustic-resolution", type=integer(8, 4096), default=None,
                   help="light-map resolution R (default: the water's N)")
    r.add_argument("--drops", type=integer(0), default=3, help="droplets, default 3")
    r.add_argument("--seed", type=integer(0), default=None, help="random drop placement (default: fixed)")
    r.add_argument("--steps", type=integer(0), default=120, help="water steps before the first frame, default 120")
    r.add_argument("--frames", type=integer(1, 100000), default=1, help="frames to render, default 1")
    r.add_argument("--every", type=integer(1), default=2, help="water steps between frames, default 2")
    r.add_argument("--fps", type=real(0.0, 120.0, lo_open=True), default=24.0, help="GIF frame rate, default 24")
    r.add_argument("--exposure", type=real(0.0, lo_open=True), default=1.0, help="exposure for 8-bit images")
    r.add_argument("--refraction", choices=("constant", "march"), default="march",
                   help="refraction: a march of the depth buffer (default: right where objects "
                        "cross the surface) or the paper's constant distance (2-3× faster)")
    r.add_argument("--no-chromatic", action="store_true", help="one index of refraction (no dispersion)")
    r.add_argument("--out", default="pool.png",
                   help="image (.png/.exr); several frames: a pattern such as frames/%%04d.png")
    r.add_argument("--gif", default=None, help="also write the frames as an animated GIF")
    r.add_argument("--quiet", action="store_true", help="no progress bar")
    r.set_defaults(func=main)
