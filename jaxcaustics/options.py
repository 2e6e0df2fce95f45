"""Command-line option checks shared by the registered subcommands.

Typed option parsers for `argparse` (bounded integers and finite floats: a bad value is refused
while parsing, naming the option), output-path checks (outputs distinct from each other and
from the inputs, compared as resolved paths), errors re-labelled with the option the user typed,
and the progress bar (tqdm).
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import math
import os
import sys
from pathlib import Path


def integer(lo: int | None = None, hi: int | None = None):
    """An `argparse` type: an integer in `[lo, hi]` (either bound optional)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be an integer, got {text!r}") from None
        if lo is not None and value < lo:
            raise argparse.ArgumentTypeError(f"must be >= {lo}, got {value}")
        if hi is not None and value > hi:
            raise argparse.ArgumentTypeError(f"must be <= {hi}, got {value}")
        return value

    parse.__name__ = "integer"
    return parse


def real(lo: float | None = None, hi: float | None = None, *, lo_open: bool = False):
    """An `argparse` type: a finite float in `[lo, hi]` (`(lo, hi]` with `lo_open`)."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be a number, got {text!r}") from None
        if not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"must be finite, got {text!r}")
        if lo is not None and (value <= lo if lo_open else value < lo):
            raise argparse.ArgumentTypeError(f"must be {'>' if lo_open else '>='} {lo:g}, got {value:g}")
        if hi is not None and value > hi:
            raise argparse.ArgumentTypeError(f"must be <= {hi:g}, got {value:g}")
        return value

    parse.__name__ = "number"
    return parse


@contextlib.contextmanager
def option(name: str):
    """Re-raise a `ValueError`/`TypeError` (as `ValueError`) or an `OSError` from the block
    with `name` (the option as typed, e.g. `--drops`) in front, so messages point at the
    command line."""
    try:
        yield
    except (ValueError, TypeError) as e:
        raise ValueError(f"{name}: {e}") from e
    except OSError as e:
        raise OSError(f"{name}: {e}") from e


@functools.lru_cache(maxsize=64)
def _resolved_folder(folder: str) -> str:
    """`folder` (absolute) with its links resolved."""
    return str(Path(folder).resolve())


def _identities(path: str):
    """Keys under which two paths are the same file: the path with its folder resolved, and the
    inode of an existing file (symbolic and hard links, case-insensitive file systems)."""
    folder, name = os.path.split(os.path.join(os.getcwd(), path))  # not normalised: links first
    keys = [("path", os.path.join(_resolved_folder(folder), name))]
    try:
        st = os.stat(path)
        keys.append(("inode", (st.st_dev, st.st_ino)))
    except OSError:
        pass
    return keys


def check_distinct(outputs, inputs=()) -> None:
    """Raise `ValueError` if two outputs, or an output and an input, are the same file.

    `outputs` and `inputs` are `(option, path)` pairs; paths are compared resolved (and by inode
    where they exist), so `x.png` and `./x.png` collide. Linear in the number of paths.
    """
    seen = {}
    for name, path in inputs:
        for key in _identities(os.fspath(path)):
            seen.setdefault(key, ("input", name, os.fspath(path)))
    for name, path in outputs:
        path = os.fspath(path)
        keys = _identities(path)
        for key in keys:
            if key in seen:
                kind, other, other_path = seen[key]
                if kind == "input":
                    raise ValueError(f"{name} {path!r} would overwrite the input {other} {other_path!r}")
                raise ValueError(f"{name} {path!r} is the same file as {other} {other_path!r}")
        for key in keys:
            seen[key] = ("output", name, path)


def progress(total: int, desc: str, *, quiet: bool = False):
    """A tqdm bar on stderr: off with `quiet`; on a non-terminal stderr (a log) it updates at
    most every 30 s instead of continuously."""
    from tqdm import tqdm

    tty = hasattr(sys.stderr, "isatty") and sys.stderr.isatty()
    return tqdm(total=total, desc=desc, unit="step", file=sys.stderr, disable=quiet,
                mininterval=0.1 if tty else 30.0, dynamic_ncols=tty)
