"""JAX's persistent compilation cache for the command line and the examples (never at import).

First runs of a fit are compile-bound; with the cache a second run loads its programs from
disk. `enable_compile_cache()` points `jax_compilation_cache_dir` at the user's cache folder
(`$XDG_CACHE_HOME/jaxcaustics/jax`, default `~/.cache/jaxcaustics/jax`) unless the user chose
one already (`JAX_COMPILATION_CACHE_DIR` or `jax.config`) or opted out by setting
`JAXCAUSTICS_NO_COMPILE_CACHE=1`. The library itself changes no configuration: only the
`jaxcaustics` command's `main` and the example scripts call this.
"""

from __future__ import annotations

import os
from pathlib import Path

OPT_OUT = "JAXCAUSTICS_NO_COMPILE_CACHE"
"""Environment variable: set to anything but `""`/`"0"` to leave the cache off."""


def default_cache_dir() -> Path:
    """`$XDG_CACHE_HOME/jaxcaustics/jax` (default `~/.cache/jaxcaustics/jax`)."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "jaxcaustics" / "jax"


def enable_compile_cache(path=None) -> Path | None:
    """Turn on JAX's persistent compilation cache; **returns** the folder in use, or `None`
    when opted out or the folder cannot be made (then nothing changes: a cache is a speed-up,
    never a reason to fail). An already configured cache folder is kept."""
    if os.environ.get(OPT_OUT, "") not in ("", "0"):
        return None
    import jax

    current = jax.config.jax_compilation_cache_dir
    if current:
        return Path(current)
    folder = Path(path) if path is not None else default_cache_dir()
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    return folder
