"""Compiled fit programs kept on disk as `jax.export` artefacts, so a second run skips tracing.

A second run of a fit finds its XLA binaries in JAX's persistent compilation cache, but JAX
must still trace the Python function and lower it to StableHLO to compute the cache key: for
a drop fit's stage solve (optimistix's Levenberg–Marquardt around the water simulation and
the caustic render) that is most of a warm run. `program(name, fn)` returns a callable that,
when JAX's persistent cache is on (`jax_compilation_cache_dir`, as the command line sets it;
never switched on here), serialises the exported program (`jax.export`) into
`<cache>/jaxcaustics-programs/` (pickled `Exported` fields, no VJP) on its first call and deserialises it on later runs: the
call then lowers a wrapper around the stored module and loads its binary from the cache.

The file name is a hash of everything that makes the program: its name, the shapes and
dtypes of the array arguments, the static part of the arguments (tree structure and
`equinox.tree_pformat`), the versions of jax, jaxlib, equinox, optimistix and lineax, and
the source of the `inverse` and `jaxcaustics` packages (an edited checkout exports anew).
Without a cache folder, or if exporting fails, the program runs through `equinox.filter_jit`
as before. Files are written atomically.
"""

from __future__ import annotations

import functools
import hashlib
import os
import tempfile
import threading
from pathlib import Path

import equinox as eqx
import jax

FOLDER = "jaxcaustics-programs"
"""Subfolder of JAX's persistent cache folder holding the serialised programs."""


@functools.cache
def _source_hash() -> str:
    """Hash of the installed versions and of the `inverse` and `jaxcaustics` sources."""
    import importlib.metadata as md

    import jaxcaustics

    h = hashlib.sha256()
    for dist in ("jax", "jaxlib", "equinox", "optimistix", "lineax"):
        try:
            h.update(f"{dist}={md.version(dist)};".encode())
        except md.PackageNotFoundError:
            h.update(f"{dist}=?;".encode())
    for root in (Path(__file__).parent, Path(jaxcaustics.__file__).parent):
        for f in sorted(root.rglob("*.py")):
            h.update(str(f.relative_to(root)).encode())
            h.update(f.read_bytes())
    return h.hexdigest()


def _folder() -> Path | None:
    cache = jax.config.jax_compilation_cache_dir
    return Path(cache) / FOLDER if cache else None


def _key(name: str, dynamic, static) -> str:
    leaves, treedef = jax.tree_util.tree_flatten(dynamic)
    spec = ";".join(f"{x.shape}{x.dtype}" for x in leaves)
    h = hashlib.sha256()
    for part in (name, _source_hash(), spec, str(treedef),
                 str(jax.tree_util.tree_structure(static)), eqx.tree_pformat(static)):
        h.update(part.encode())
        h.update(b"\0")
    return h.hexdigest()[:32]


def _write_atomic(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _dump(exported) -> bytes:
    """The fields of a `jax.export.Exported` pickled (`Exported.serialize` needs the
    `flatbuffers` package, which this project does not depend on), less its VJP."""
    import dataclasses
    import pickle

    fields = {f.name: getattr(exported, f.name) for f in dataclasses.fields(exported)
              if f.name != "_get_vjp"}
    return pickle.dumps(fields, protocol=pickle.HIGHEST_PROTOCOL)


def _load(data: bytes):
    """`_dump`'s inverse (the file is the user's own cache, as trusted as JAX's)."""
    import pickle

    return jax.export.Exported(**pickle.loads(data), _get_vjp=None)


def _export(fn, spec):
    """`jax.export.export` of `fn`; custom calls without a cross-version compatibility
    guarantee (LAPACK's `ormqr` in lineax's QR solve) are allowed: the artefact is only read
    back by the same versions (they are part of its file name)."""
    import re

    checks = []
    for _ in range(8):
        try:
            return jax.export.export(jax.jit(fn), disabled_checks=checks)(spec)
        except ValueError as e:
            names = set(re.findall(r"custom_call @([A-Za-z0-9_.]+)", str(e)))
            if "custom calls" not in str(e) or not names:
                raise
            checks += [jax.export.DisabledSafetyCheck.custom_call(n) for n in sorted(names)]
    raise RuntimeError("too many custom calls to allow")


class _Program:
    """`fn` (a function of arrays and static pytrees returning arrays) through stored
    `jax.export` artefacts where a cache folder is configured (see the module docstring)."""

    def __init__(self, name: str, fn):
        self.name, self.fn = name, fn
        self.jitted = eqx.filter_jit(fn)
        self._calls = {}  # key → jitted call of the exported (or deserialised) program
        self._lock = threading.Lock()

    def _call_for(self, args):
        folder = _folder()
        if folder is None:
            return None
        dynamic, static = eqx.partition(args, eqx.is_array)
        key = _key(self.name, dynamic, static)
        with self._lock:
            call = self._calls.get(key)
            if call is not None:
                return call
            path = folder / f"{self.name}-{key}.bin"
            exported = None
            if path.exists():
                try:
                    exported = _load(path.read_bytes())
                except Exception:  # noqa: BLE001 - a damaged file is exported again
                    exported = None
            if exported is None:
                try:
                    leaves, treedef = jax.tree_util.tree_flatten(dynamic)

                    def flat(leaves):
                        dyn = jax.tree_util.tree_unflatten(treedef, leaves)
                        return self.fn(*eqx.combine(dyn, static))

                    spec = [jax.ShapeDtypeStruct(x.shape, x.dtype) for x in leaves]
                    exported = _export(flat, spec)
                    _write_atomic(path, _dump(exported))
                except Exception as e:  # noqa: BLE001 - not exportable: plain jit
                    if os.environ.get("JAXCAUSTICS_DEBUG_PROGRAMS"):
                        raise
                    self._calls[key] = False
                    return False
            call = jax.jit(exported.call)
            self._calls[key] = call
            return call

    def _dynamic(self, args):
        return jax.tree_util.tree_leaves(eqx.partition(args, eqx.is_array)[0])

    def __call__(self, *args):
        call = self._call_for(args)
        if not call:
            return self.jitted(*args)
        return call(self._dynamic(args))

    def prepare(self, *args) -> None:
        """Trace (or load), lower and compile the program for `args` (shapes) now."""
        call = self._call_for(args)
        if not call:
            self.jitted.lower(*args).compile()
        else:
            call.lower(self._dynamic(args)).compile()


def program(name: str, fn) -> _Program:
    """`fn` compiled, stored across runs where JAX's persistent cache is on (module docstring)."""
    return _Program(name, fn)
