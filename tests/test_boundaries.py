"""Package boundaries (DESIGN.md): `jaxcaustics` ← `inverse` ← `render`'s viewer.

`jaxcaustics` never imports `inverse` or `render`, `inverse` never imports `render`, and
`render` imports `inverse` only in its viewer. Checked twice: every submodule is imported in a
fresh interpreter and `sys.modules` inspected, and every source file is parsed with `ast` for
imports anywhere in it (so lazy imports inside functions are caught too).
"""

from __future__ import annotations

import ast
import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# package → (top-level packages it must not import, submodules exempt from that rule)
RULES = {
    "jaxcaustics": ({"inverse", "render"}, ()),
    "inverse": ({"render"}, ()),
    "render": ({"inverse"}, ("render.viewer",)),
}

PROBE = """
import importlib, json, pkgutil, sys
package, forbidden, exempt = sys.argv[1], set(json.loads(sys.argv[2])), tuple(json.loads(sys.argv[3]))
names, bad = [], {}

def visit(name):
    # pkgutil's walk, without importing the exempt subpackages (walk_packages would)
    if name.startswith(exempt) or bad:
        return
    module = importlib.import_module(name)
    names.append(name)
    leaked = sorted(f for f in forbidden if f in sys.modules)
    if leaked:
        bad[name] = leaked
    for info in pkgutil.iter_modules(getattr(module, "__path__", []), name + "."):
        visit(info.name)

visit(package)
print(json.dumps({"modules": names, "bad": bad}))
"""


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imported_modules(source: str, module: str, is_package: bool = False) -> set[str]:
    """Every module an `import`, `from … import`, `importlib.import_module("…")` or
    `__import__("…")` anywhere in `source` names (relative imports resolved against `module`)."""
    found = set()
    package = module if is_package else module.rpartition(".")[0]
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = importlib.util.resolve_name("." * node.level + (node.module or ""), package)
            else:
                base = node.module or ""
            found.add(base)
            found.update(f"{base}.{alias.name}" for alias in node.names)
        elif isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant):
            f = node.func
            name = f.attr if isinstance(f, ast.Attribute) else getattr(f, "id", "")
            if name in ("import_module", "__import__") and isinstance(node.args[0].value, str):
                found.add(node.args[0].value)
    return found


def _sources(package: str):
    return sorted((ROOT / package).rglob("*.py"))


@pytest.mark.parametrize("package", sorted(RULES))
def test_importing_every_submodule_keeps_the_boundary(package):
    forbidden, exempt = RULES[package]
    r = subprocess.run([sys.executable, "-c", PROBE, package, json.dumps(sorted(forbidden)),
                        json.dumps(list(exempt))], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    result = json.loads(r.stdout.strip().splitlines()[-1])
    assert result["bad"] == {}, f"importing {result['bad']} pulled in a forbidden package"
    on_disk = {_module_name(p) for p in _sources(package) if not _module_name(p).startswith(exempt)}
    assert on_disk <= set(result["modules"]), on_disk - set(result["modules"])  # every module walked


@pytest.mark.parametrize("package", sorted(RULES))
def test_no_source_names_a_forbidden_package(package):
    forbidden, exempt = RULES[package]
    files = _sources(package)
    assert files, f"no sources found for {package}"
    bad = {}
    for path in files:
        module = _module_name(path)
        if module.startswith(exempt):
            continue
        names = imported_modules(path.read_text("utf-8"), module, path.name == "__init__.py")
        hits = sorted(n for n in names if n.split(".")[0] in forbidden)
        if hits:
            bad[str(path.relative_to(ROOT))] = hits
    assert bad == {}


def test_the_scan_sees_lazy_and_dynamic_imports():
    source = (
        "import numpy\n"
        "def f():\n    import inverse.cli\n"
        "def g():\n    from render import frame\n"
        "def h():\n    importlib.import_module('inverse.bench')\n"
        "from . import files\n"
    )
    names = imported_modules(source, "jaxcaustics.cli")
    assert {"inverse.cli", "render", "inverse.bench", "jaxcaustics.files"} <= names
    assert not {n for n in imported_modules("import numpy as np\n", "x") if n.startswith(("inverse", "render"))}


def test_examples_do_not_import_cli_modules():
    for path in sorted((ROOT / "examples").glob("*.py")):
        names = imported_modules(path.read_text("utf-8"), path.stem)
        cli = sorted(n for n in names if n.split(".")[-1] == "cli" or ".cli." in n)
        assert cli == [], f"{path.name} imports {cli}"
