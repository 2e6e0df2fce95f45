"""The `jaxcaustics` command: a registry of subcommands, and the `simulate` and `bench` ones.

Subcommands are registered by the packages that own them, in the entry-point group
`jaxcaustics.commands`: each entry is a function `add(subparsers)` that adds its parser and sets
`func` (called with the parsed arguments, returning the exit status). Benchmarks are registered
likewise in `jaxcaustics.benchmarks` (each entry a `main(args)`). This package imports no
subcommand's package itself.

Every option is checked before any work or any file is written. Failures are one line on stderr,
`jaxcaustics CMD: error: ...`, naming the option, and a non-zero exit: 2 for bad arguments,
1 for failures while running (files, memory), 130 when interrupted.
"""

from __future__ import annotations

import argparse
import sys
from importlib.metadata import entry_points
from pathlib import Path

from .files import check_output_folder
from .options import check_distinct, integer, option, progress, real

COMMANDS = "jaxcaustics.commands"
BENCHMARKS = "jaxcaustics.benchmarks"
MAX_SIZE = 46340  # N² cells stay below 2**31 (int32 indices)


class Parser(argparse.ArgumentParser):
    """`argparse` with one-line errors (`PROG: error: MESSAGE`, exit 2) and no usage dump."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _registered(group: str) -> dict:
    """name → entry point in `group`, first registration of a name winning (an editable install
    seen twice on `sys.path` lists its entry points twice)."""
    found = {}
    for ep in entry_points(group=group):
        found.setdefault(ep.name, ep)
    return found


def numbered(path: Path, index: int) -> Path:
    """`path` with a frame number: `h.png` → `h_0001.png`."""
    return path.with_name(f"{path.stem}_{index:04d}{path.suffix}")


def cmd_simulate(args) -> int:
    """Run `jaxcaustics simulate`: the default pool with droplets; heights (and caustics)."""
    import numpy as np

    import jaxcaustics as jc
    from jaxcaustics.image import caustics_to_image, check_writable, heights_to_image
    from jaxcaustics.drops import default_drops
    from jaxcaustics.caustics import model_refine

    with option("--out"):
        out = check_writable(args.out, 1)
    caustics_out = None
    if args.caustics is not None:
        with option("--caustics"):
            caustics_out = check_writable(args.caustics, 1)
    frames = args.steps // args.save_every if args.save_every else 0
    outputs = [("--out", out)] + ([("--caustics", caustics_out)] if caustics_out else [])
    named = list(outputs)
    for k in range(1, frames + 1):
        named += [(f"{name} frame {k}", numbered(p, k)) for name, p in outputs]
    check_distinct(named)
    for name, p in named[len(outputs):]:
        if p.is_dir():
            raise ValueError(f"{name}: output path {str(p)!r} is a directory")
    with option("--coupling/--attenuation/--boundary"):
        params = jc.WaterParams(args.coupling, args.attenuation, args.boundary)
    with option("--drops"):
        drops = default_drops(args.drops, args.seed, args.steps)
    resolution = args.resolution if args.resolution is not None else args.size

    def caustic_map(height):
        with option("--caustics"):
            return np.asarray(jc.floor_caustics(height, depth=args.depth, resolution=resolution,
                                                refine=model_refine(height.shape[-1])))

    def write(name, path, image):
        with option(name):
            jc.write_image(path, image)

    state = jc.rest_state(args.size)
    chunk = args.save_every or max(1, args.steps // 50)
    done, frame = 0, 0
    with progress(args.steps, "simulate", quiet=args.quiet) as bar:
        while done < args.steps:
            n = min(chunk, args.steps - done)
            state = jc.simulate(state, params, n, drops=drops, start=done)
            done += n
            if args.save_every and n == args.save_every:
                frame += 1
                h = np.asarray(state.height)
                floor = caustic_map(state.height) if caustics_out else None
                write("--out", numbered(out, frame), heights_to_image(h, out))
                if caustics_out:
                    write("--caustics", numbered(caustics_out, frame),
                          caustics_to_image(floor, caustics_out))
            bar.update(n)
    h = np.asarray(state.height)
    floor = caustic_map(state.height) if caustics_out else None  # may fail: before writing
    write("--out", out, heights_to_image(h, out))
    print(f"wrote {out} ({args.size}² heights, {args.steps} steps, {args.drops} drops, "
          f"max |h| = {np.max(np.abs(h)):.4g})")
    if caustics_out:
        write("--caustics", caustics_out, caustics_to_image(floor, caustics_out))
        print(f"wrote {caustics_out} ({resolution}² floor caustics at depth {args.depth:g})")
    return 0


def add_simulate(sub) -> None:
    """Register `jaxcaustics simulate` on the subparsers `sub`."""
    s = sub.add_parser("simulate", help="simulate the default pool with droplets")
    s.add_argument("--size", type=integer(2, MAX_SIZE), default=256, help="water grid N (N×N), default 256")
    s.add_argument("--steps", type=integer(0), default=200, help="number of updates, default 200")
    s.add_argument("--drops", type=integer(0), default=3,
                   help="number of droplets, default 3 (fixed places, falling at steps 0, 20, 45; "
                        "compressed into the first half of runs shorter than 90 steps; --seed: "
                        "random places and steps in the first quarter)")
    s.add_argument("--seed", type=integer(0), default=None, help="random drop placement (default: fixed)")
    s.add_argument("--coupling", type=real(0.0, lo_open=True), default=0.5, help="k, default 0.5 (the paper)")
    s.add_argument("--attenuation", type=real(0.0, 1.0), default=0.995, help="λ in [0, 1], default 0.995")
    s.add_argument("--boundary", choices=("reflect", "periodic"), default="reflect")
    s.add_argument("--out", default="heights.png", help="heightfield image (.png/.exr)")
    s.add_argument("--caustics", default=None,
                   help="also write the floor caustic map here (through the heights' cubic "
                        "refinement up to 128² water, as the drop fits model it)")
    s.add_argument("--resolution", type=integer(1, MAX_SIZE), default=None,
                   help="caustic map R (default N)")
    s.add_argument("--depth", type=real(0.0, lo_open=True), default=1.0, help="pool depth > 0, default 1")
    s.add_argument("--save-every", type=integer(1), default=None,
                   help="also write numbered frames every K steps (an animation)")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.set_defaults(func=cmd_simulate)


def cmd_bench(args) -> int:
    """Run `jaxcaustics bench WHAT`: the benchmark registered under that name."""
    with option("--out"):
        check_output_folder(args.out)
    if args.host_devices is not None:
        import jax

        try:  # before any JAX operation: the CPU client is made with this many devices
            jax.config.update("jax_num_cpu_devices", args.host_devices)
        except RuntimeError as e:
            raise ValueError(f"--host-devices must be set before JAX starts: {e}") from None
    return _registered(BENCHMARKS)[args.what].load()(args)


def add_bench(sub) -> None:
    """Register `jaxcaustics bench` with the benchmarks in the `jaxcaustics.benchmarks` group."""
    b = sub.add_parser("bench", help="benchmarks: run time, error, ratios to baselines")
    b.add_argument("what", choices=sorted(_registered(BENCHMARKS)))
    b.add_argument("--quick", action="store_true", help="small sizes, few repeats (smoke run)")
    b.add_argument("--out", default="bench", help="folder for JSON/PNG results")
    b.add_argument("--host-devices", type=integer(1, 1024), default=None, metavar="K",
                   help="split the host CPU into K JAX devices: the batched fits of `bench "
                        "design` and `bench inverse` shard their batch over jax.devices()")
    b.set_defaults(func=cmd_bench)


def _unavailable(sub, name: str, why: str) -> None:
    """A subcommand whose registration failed: it exists, and says why it cannot run."""
    p = sub.add_parser(name, help=f"(unavailable: {why})", add_help=False)
    p.add_argument("rest", nargs=argparse.REMAINDER)

    def fail(args):
        raise RuntimeError(f"the {name} command is unavailable: {why}")

    p.set_defaults(func=fail)


def _wanted(argv, names) -> str | None:
    """The subcommand `argv` names (its first non-option word), if it is a registered one."""
    for word in argv:
        if not word.startswith("-"):
            return word if word in names else None
    return None


def build_parser(argv=None) -> argparse.ArgumentParser:
    """The `jaxcaustics` parser with the subcommands registered in `jaxcaustics.commands`.

    Given the `argv` to parse, only the named subcommand's registration is loaded (others get
    a placeholder), so running one command imports no other command's package; without a
    command (`--help`) every registration is loaded for its help line.
    """
    p = Parser(prog="jaxcaustics", description="Differentiable water simulation and caustics in JAX.")
    sub = p.add_subparsers(dest="command", required=True, metavar="command")
    registered = _registered(COMMANDS)
    wanted = None if argv is None else _wanted(argv, registered)
    for name, ep in sorted(registered.items()):
        if wanted is not None and name != wanted:
            sub.add_parser(name, add_help=False)  # not loaded: only its name is needed here
            continue
        try:
            add = ep.load()
        except Exception as e:  # noqa: BLE001 - a broken plugin must not break the others
            _unavailable(sub, name, f"{type(e).__name__}: {e}")
            continue
        add(sub)
    return p


def _one_line(e: BaseException) -> str:
    text = " ".join(str(e).split())
    return text or type(e).__name__


def main(argv=None) -> int:
    """Entry point of the `jaxcaustics` command; returns the exit status (argument errors
    and `--help` return it too, rather than raising `SystemExit`)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        args = build_parser(argv).parse_args(argv)
    except SystemExit as e:
        return e.code if isinstance(e.code, int) else (0 if e.code is None else 2)
    prefix = f"jaxcaustics {args.command}: error:"
    from .compile_cache import enable_compile_cache
    from .host_memory import keep_freed_memory

    enable_compile_cache()  # first runs are compile-bound; JAXCAUSTICS_NO_COMPILE_CACHE=1 opts out
    keep_freed_memory()  # no page faults per call; JAXCAUSTICS_RETURN_FREED_MEMORY=1 opts out
    try:
        return args.func(args)
    except (ValueError, TypeError) as e:
        print(f"{prefix} {_one_line(e)}", file=sys.stderr)
        return 2
    except MemoryError:
        print(f"{prefix} out of memory (try a smaller --size or --resolution)", file=sys.stderr)
        return 1
    except OSError as e:
        print(f"{prefix} {_one_line(e)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"{prefix} interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # noqa: BLE001 - the command line shows no tracebacks
        message = _one_line(e)
        if "RESOURCE_EXHAUSTED" in message or "out of memory" in message.lower():
            message = f"out of memory (try a smaller --size or --resolution): {message}"
        print(f"{prefix} {type(e).__name__}: {message}", file=sys.stderr)
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
