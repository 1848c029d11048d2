"""The library's layering (ARCHITECTURE.md): every module imports only its own layer or lower ones."""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "nfrtool"

#: layer of each module (package path relative to nfrtool/, without .py); lower imports nothing above it
LAYERS: dict[str, int] = {}
_TABLE = {
    0: ["core", "errors", "progress", "__init__"],                  # errors, files, paths, messages
    1: ["geometry", "render", "remesh"],                             # arrays and operators, rasteriser
    2: ["io", "aus", "gltf", "usd", "fbx", "viewer", "exchange"],    # formats
    3: ["ict", "procedural", "augment"],                             # faces
    4: ["standardize", "frame", "fit", "correspond", "transfer", "diffusionnet", "model", "data", "train",
        "evaluate", "fitcache"],                                     # standardize / rig fitting / neural model
    5: ["backends"],                                                 # retarget back ends
    6: ["retarget", "demo", "jobs"],                                 # jobs
    7: ["cli"],                                                      # command line
}
for _rank, _names in _TABLE.items():
    for _n in _names:
        LAYERS[_n] = _rank


def _layer(module: str) -> int | None:
    """Layer of ``nfrtool.<module>`` (its first component decides, e.g. ``backends.rig`` -> backends)."""
    head = module.split(".")[0]
    if module.startswith("cli_"):
        head = "cli"
    return LAYERS.get(head)


def _modules() -> list[Path]:
    return sorted(p for p in PKG.rglob("*.py"))


def _imports(path: Path) -> set[str]:
    """nfrtool modules imported anywhere in ``path`` (module level and inside functions)."""
    rel = path.relative_to(PKG).with_suffix("")
    pkg_parts = list(rel.parts[:-1]) if rel.name != "__init__" else list(rel.parts[:-1])
    tree = ast.parse(path.read_text())
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg_parts[: len(pkg_parts) - (node.level - 1)] if node.level > 1 else pkg_parts
                mod = ".".join([*base, *(node.module.split(".") if node.module else [])])
                if not node.module:  # from . import x
                    out.update(".".join([*base, a.name]) for a in node.names)
                    continue
            elif node.module and node.module.split(".")[0] == "nfrtool":
                mod = node.module.partition(".")[2]
            else:
                continue
            if mod:
                out.add(mod)
        elif isinstance(node, ast.Import):
            out.update(a.name.partition(".")[2] for a in node.names if a.name.startswith("nfrtool."))
    return out


def _own(path: Path) -> str:
    rel = path.relative_to(PKG).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__" and len(parts) > 1:
        parts = parts[:-1]
    return ".".join(parts)


@pytest.mark.parametrize("path", _modules(), ids=lambda p: str(p.relative_to(PKG)))
def test_module_has_a_layer_and_imports_only_downwards(path: Path):
    own = _own(path)
    rank = _layer(own)
    assert rank is not None, f"nfrtool/{path.relative_to(PKG)}: add it to the layer table (tests/test_layers.py, ARCHITECTURE.md)"
    upward = sorted(m for m in _imports(path) if (_layer(m) or 0) > rank)
    assert not upward, f"nfrtool/{path.relative_to(PKG)} (layer {rank}) imports upward: {upward}"


def test_layer_table_knows_the_whole_package():
    known = {_layer(_own(p)) for p in _modules()}
    assert None not in known
