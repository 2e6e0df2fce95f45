"""The `view` subcommand: `jaxcaustics view [--scene pool] [--size N] [--port P] [--host H]
[--no-browser]`. Registered through the `jaxcaustics.commands` entry-point group
(`view = "render.viewer.cli:add_parser"`); the web framework is imported only when it runs."""

from __future__ import annotations

import sys


def _positive(text: str) -> int:
    import argparse

    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if value < 8:
        raise argparse.ArgumentTypeError(f"must be >= 8, got {value}")
    return value


def _port(text: str) -> int:
    import argparse

    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a port number, got {text!r}") from None
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"a port is 0..65535 (0: any free port), got {value}")
    return value


def add_parser(subparsers):
    """Register `view` on an `argparse` subparsers object; returns the new parser."""
    p = subparsers.add_parser(
        "view", help="interactive viewer in the browser: click the water to make waves",
        description="Serve the live pool on a local web page (127.0.0.1 unless --host says "
                    "otherwise) and open it in the browser. Click or drag on the water for "
                    "droplets; Ctrl-C stops the server.")
    from jaxcaustics.scene.presets import PRESETS

    p.add_argument("--scene", choices=sorted(PRESETS), default="pool",
                   help="scene to show with the 3-D renderer (default pool)")
    p.add_argument("--size", type=_positive, default=128, help="water grid N (default 128)")
    p.add_argument("--frame-size", type=_positive, default=512,
                   help="frame width and height in pixels (default 512)")
    p.add_argument("--rate", type=float, default=60.0,
                   help="simulation steps per second (default 60)")
    p.add_argument("--port", type=_port, default=8765, help="TCP port (default 8765; 0: any free)")
    p.add_argument("--host", default="127.0.0.1",
                   help="interface to listen on (default 127.0.0.1, this machine only)")
    p.add_argument("--renderer", default="auto",
                   help="'auto' (the 3-D frame renderer where available), 'topdown' or 'frame'")
    p.add_argument("--no-browser", action="store_true", help="do not open a browser")
    p.add_argument("--exit-on-close", action="store_true",
                   help="stop the server when the last page closes")
    p.set_defaults(func=run)
    return p


def run(args) -> int:
    """Start the viewer for parsed `args`; 0 on a clean stop, 2 when it cannot start."""
    try:
        from .renderer import make_renderer
        from .server import Viewer, ViewerError, serve
    except ImportError as e:  # the viewer's extra is not installed
        print(f"jaxcaustics view: error: {e.name or e} is missing; install the viewer extra: "
              "pip install 'jaxcaustics[viewer]'", file=sys.stderr)
        return 2
    if not args.rate > 0:
        print(f"jaxcaustics view: error: --rate must be > 0, got {args.rate}", file=sys.stderr)
        return 2
    try:
        renderer = make_renderer(args.renderer, args.frame_size, scene=args.scene)
        viewer = Viewer(renderer, size=args.size, host=args.host, port=args.port, rate=args.rate,
                        exit_on_close=args.exit_on_close)
        serve(viewer, open_browser=not args.no_browser)
    except (ViewerError, ValueError) as e:
        print(f"jaxcaustics view: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # a second Ctrl-C during shutdown
        pass
    return 0


def main(argv=None) -> int:
    """`python -m render.viewer.cli` without the `jaxcaustics` command."""
    import argparse

    parser = argparse.ArgumentParser(prog="jaxcaustics")
    sub = parser.add_subparsers(dest="command", required=True)
    add_parser(sub)
    args = parser.parse_args(argv)
    return args.func(args)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
