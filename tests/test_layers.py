"""The library's layering (ARCHITECTURE.md): every folder of nfrtool/ is one layer, and

* a module imports only its own layer or lower ones (module level and inside functions);
* the imports inside a layer have no circle;
* no module imports another module's private (``_name``) definitions;
* the tree ARCHITECTURE.md draws is the tree on disk.
"""
from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "nfrtool"

#: rank of each top-level package of nfrtool/ (lower imports nothing above it); standardize, rigfit and
#: nn are the method layer, ordered among themselves so that they never import each other in a circle
LAYERS: dict[str, float] = {
    "core": 0,          # errors, files, paths, progress, cache
    "geometry": 1,      # arrays and operators, Poisson, alignment, proximity, remeshing, rendering
    "exchange": 2,      # the Mesh type and every file format
    "faces": 3,         # ICT, procedural faces, augmentation
    "standardize": 4.0,  # template, repair, pose, cut, report, frame
    "rigfit": 4.1,      # ICT rig fitting, dense correspondence, fit cache
    "nn": 4.2,          # the network, code fitting, checkpoints, data, evaluation, training
    "backends": 5,      # what --method chooses from
    "jobs": 6,          # file-level work
    "cli": 7,           # command line
}
#: the only modules directly in nfrtool/
TOP_FILES = {"__init__.py"}


def _name(path: Path) -> str:
    parts = list(path.relative_to(PKG).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(["nfrtool", *parts])


MODULES = {_name(p): p for p in sorted(PKG.rglob("*.py"))}


def _layer(module: str) -> float | None:
    parts = module.split(".")
    if len(parts) == 1:
        return -1  # nfrtool/__init__: the flat public API, imported by nobody inside the package
    return LAYERS.get(parts[1])


def _imports(path: Path) -> list[tuple[str, list[str]]]:
    """(module, imported names) of every nfrtool import in ``path``, relative ones resolved."""
    me = _name(path).split(".")
    pkg = me if path.name == "__init__.py" else me[:-1]
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg[: len(pkg) - (node.level - 1)]
                mod = ".".join([*base, *(node.module.split(".") if node.module else [])])
            else:
                mod = node.module or ""
            if not mod.startswith("nfrtool"):
                continue
            names = [a.name for a in node.names]
            subs = [f"{mod}.{n}" for n in names if f"{mod}.{n}" in MODULES]
            out.append((mod, [n for n in names if f"{mod}.{n}" not in MODULES]))
            out.extend((s, []) for s in subs)
        elif isinstance(node, ast.Import):
            out.extend((a.name, []) for a in node.names if a.name.startswith("nfrtool"))
    return out


def _deps(path: Path) -> set[str]:
    return {m for m, _ in _imports(path) if m in MODULES and m != _name(path)}


@pytest.mark.parametrize("path", list(MODULES.values()), ids=lambda p: str(p.relative_to(PKG)))
def test_module_has_a_layer_and_imports_only_downwards(path: Path):
    own = _name(path)
    rank = _layer(own)
    assert rank is not None, f"nfrtool/{path.relative_to(PKG)}: its folder is no layer (tests/test_layers.py, ARCHITECTURE.md)"
    upward = sorted(m for m in _deps(path) if (_layer(m) or 0) > rank)
    assert not upward, f"nfrtool/{path.relative_to(PKG)} (layer {rank}) imports upward: {upward}"


def test_every_module_lives_in_a_layer_folder():
    loose = sorted(p.name for p in PKG.glob("*.py") if p.name not in TOP_FILES)
    assert not loose, f"modules directly in nfrtool/: {loose}"
    folders = sorted(p.name for p in PKG.iterdir() if p.is_dir() and (p / "__init__.py").exists())
    assert set(folders) == set(LAYERS), folders


def test_no_private_imports_across_modules():
    bad = []
    for own, path in MODULES.items():
        for mod, names in _imports(path):
            if mod != own:
                bad += [f"{path.relative_to(ROOT)}: {mod}.{n}" for n in names if n.startswith("_") and not n.startswith("__")]
    assert not bad, "private names imported from another module:\n" + "\n".join(bad)


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in graph:
        if v not in index:
            visit(v)
    return out


def test_no_import_circles():
    graph = {m: _deps(p) for m, p in MODULES.items()}
    assert not _cycles(graph), _cycles(graph)


def test_cycle_finder_finds_a_circle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_architecture_tree_matches_the_folders():
    """Every ``nfrtool/<folder>/<module>.py`` the tree in ARCHITECTURE.md names exists, and every module is named."""
    text = (ROOT / "ARCHITECTURE.md").read_text()
    tree = text[text.index("```text"):]
    tree = tree[: tree.index("```", 7)]
    named, top, sub = set(), None, None
    for line in tree.splitlines()[2:]:  # after "nfrtool/"
        m = re.match(r"^( *)([\w./]+)", line)
        if not m:
            continue
        depth, item = len(m.group(1)) // 2, m.group(2)
        if item.endswith("/"):
            top, sub = (item.strip("/"), None) if depth == 1 else (top, item.strip("/"))
        elif item.endswith(".py"):
            named.add("/".join([*([top] if depth >= 2 else []), *([sub] if depth >= 3 else []), item]))
    on_disk = {str(p.relative_to(PKG)) for p in PKG.rglob("*.py") if p.name != "__init__.py" or p.parent == PKG}
    named_files = named
    assert on_disk - named_files == set(), f"modules missing from ARCHITECTURE.md's tree: {sorted(on_disk - named_files)}"
    assert named_files - on_disk == set(), f"ARCHITECTURE.md names modules that do not exist: {sorted(named_files - on_disk)}"


#: the longest a function may be (lines from ``def`` to its end)
MAX_FUNCTION_LINES = 80
#: the longest a module may be
MAX_MODULE_LINES = 700


def test_no_function_or_module_too_long():
    long_fns, long_mods = [], []
    for path in MODULES.values():
        text = path.read_text()
        if len(text.splitlines()) > MAX_MODULE_LINES:
            long_mods.append(f"{path.relative_to(ROOT)}: {len(text.splitlines())} lines")
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                if n > MAX_FUNCTION_LINES:
                    long_fns.append(f"{path.relative_to(ROOT)}:{node.lineno} {node.name}: {n} lines")
    assert not long_mods, long_mods
    assert not long_fns, long_fns
