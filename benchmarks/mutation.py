"""Mutation check: does the test suite fail when the product breaks?

Run by hand (CPU-heavy: one quick-tier run per mutation, plus the slow tier where the quick one passes):

    python benchmarks/mutation.py                       # every mutation, quick tier then the slow tier
    python benchmarks/mutation.py --only poisson-zeros  # one mutation
    python benchmarks/mutation.py --slow tests/test_e2e.py tests/test_fit.py   # a named slow subset
    python benchmarks/mutation.py --list                # the mutations and where they apply

The repository's tracked files (``git ls-files``) are copied to a temporary folder; each mutation is
a textual source patch located by function name through :mod:`ast` (so it survives refactoring: a
target that is not found is an error, never a silent no-op), applied to the copy, and the copy's
tests are run with ``PYTHONPATH`` pointing at it (checked: the copy's ``nfrtool`` is the one
imported) and ``CI=true`` (missing data fails instead of skipping). Tiers: ``pytest -m "not slow"``
(quick), then, if that passed, ``pytest -m slow`` (the rest of the full suite, or the ``--slow``
subset). Tests that already fail without a mutation (the baseline, run first) are deselected.
Prints a Markdown table: mutation | caught by quick tier | caught by full suite | first failing tests.
"""
from __future__ import annotations

import argparse
import ast
import os
import re
import shutil
import subprocess
import sys
import tempfile
import textwrap
import time
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


# --------------------------------------------------------------------------- patching


class PatchError(RuntimeError):
    """A mutation's target was not found in the source: the mutation must be updated."""


def _find_function(tree: ast.Module, qualname: str) -> ast.FunctionDef:
    """The (async) function ``name`` or ``Class.name`` in a module, at any nesting."""
    parts = qualname.split(".")

    def search(body, names):
        for node in body:
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and node.name == names[0] and len(names) == 1:
                return node
            if isinstance(node, ast.ClassDef) and node.name == names[0] and len(names) > 1:
                found = search(node.body, names[1:])
                if found is not None:
                    return found
        return None

    fn = search(tree.body, parts)
    if fn is None:
        raise PatchError(f"function {qualname!r} not found")
    return fn


def prepend_to_function(src: str, qualname: str, code: str) -> str:
    """``code`` inserted as the first statements of ``qualname`` (after its docstring)."""
    tree = ast.parse(src)
    fn = _find_function(tree, qualname)
    body = fn.body
    first = body[0]
    has_doc = isinstance(first, ast.Expr) and isinstance(getattr(first, "value", None), ast.Constant) \
        and isinstance(first.value.value, str)
    lines = src.splitlines(keepends=True)
    anchor = body[1] if has_doc and len(body) > 1 else first
    indent = re.match(r"\s*", lines[anchor.lineno - 1]).group(0)
    at = (first.end_lineno if has_doc else first.lineno - 1)
    block = textwrap.indent(textwrap.dedent(code).strip("\n") + "\n", indent)
    return "".join(lines[:at]) + block + "".join(lines[at:])


def append_module_code(src: str, code: str) -> str:
    return src.rstrip("\n") + "\n\n\n" + textwrap.dedent(code).strip("\n") + "\n"


@dataclass
class Mutation:
    """A named break of the product: ``path`` (relative to the repo) and ``patch(source) -> source``."""

    name: str
    path: str
    what: str
    patch: object
    optional: bool = False  # the file may not exist yet (a back end still being written)
    first: tuple[str, ...] = ()  # quick-tier tests run first (the tier is the same; -x stops sooner)


_UNCHANGED_TARGET = """
import numpy as _np_mut
_n = len(_np_mut.atleast_2d(_np_mut.asarray(codes)))
return _np_mut.broadcast_to(_np_mut.asarray(self.vertices, float), (_n, *_np_mut.shape(self.vertices))).copy()
"""

_SWAP_LIPS = '''
def _mutation_swap_lips(rig):
    """MUTATION: the template's upper-lip displacements swapped with the lower lip's (mirrored
    across the mouth line): the upper lip of every fitted mesh gets the lower lip's motion."""
    import dataclasses

    import numpy as _np
    from scipy.spatial import cKDTree

    from nfrtool.geometry import boundary_loops

    X, f = rig.neutral, rig.faces
    loops = sorted((L for L in boundary_loops(f) if len(L) >= 6), key=lambda L: -_np.ptp(X[L], axis=0).max())[1:]
    if not loops:
        raise RuntimeError("mutation: no mouth opening on the template")
    mouth = min(loops, key=lambda L: abs(X[L, 0].mean()))
    y0 = X[mouth, 1].mean()
    near = cKDTree(X[mouth]).query(X)[0]
    lip = (near < 1.0) & (_np.abs(X[:, 0] - X[mouth, 0].mean()) < _np.ptp(X[mouth, 0]) / 2)
    up, lo = _np.flatnonzero(lip & (X[:, 1] > y0)), _np.flatnonzero(lip & (X[:, 1] <= y0))
    mirror = X.copy()
    mirror[:, 1] = 2 * y0 - mirror[:, 1]
    E = rig.expression.copy()
    E[:, up] = rig.expression[:, lo[cKDTree(mirror[lo]).query(X[up])[1]]]
    E[:, lo] = rig.expression[:, up[cKDTree(mirror[up]).query(X[lo])[1]]]
    return dataclasses.replace(rig, expression=E)
'''


def _swap_lips(src: str) -> str:
    src = prepend_to_function(src, "blendshape_deltas", "rig = _mutation_swap_lips(rig)")
    return append_module_code(src, _SWAP_LIPS)


MUTATIONS: list[Mutation] = [
    Mutation("rig-deform-unchanged", "nfrtool/backends/rig.py",
             "rig back end: RigTarget.deform returns the unchanged target",
             lambda s: prepend_to_function(s, "RigTarget.deform", _UNCHANGED_TARGET),
             first=("tests/test_retarget.py::test_rig_target_deform_is_linear_in_the_deltas",)),
    Mutation("nfr-deform-unchanged", "nfrtool/backends/nfr.py",
             "nfr back end: NFRTarget.deform returns the unchanged target",
             lambda s: prepend_to_function(s, "NFRTarget.deform", _UNCHANGED_TARGET),
             first=("tests/test_retarget.py::test_rig_zero_weights_is_neutral",)),
    Mutation("transfer-unchanged", "nfrtool/backends/transfer.py",
             "deformation-transfer back end: transfer_frames returns the unchanged target",
             lambda s: prepend_to_function(s, "transfer_frames", """
                 import numpy as _np_mut
                 _t = _np_mut.asarray(tgt_vertices, float)
                 return _np_mut.broadcast_to(_t, (len(src_frames), *_t.shape)).copy()
             """), optional=True, first=("tests/test_backend_transfer.py",)),
    Mutation("poisson-zeros", "nfrtool/geometry.py",
             "PoissonSolver.solve returns zeros",
             lambda s: prepend_to_function(s, "PoissonSolver.solve", """
                 import numpy as _np_mut
                 _J = _np_mut.asarray(J)
                 return _np_mut.zeros((self.n_vertices, 3) if _J.ndim == 3 else (_J.shape[0], self.n_vertices, 3))
             """), first=("tests/test_geometry.py",)),
    Mutation("no-eye-mouth-cut", "nfrtool/standardize.py",
             "standardization skips the eye/mouth cut (_cut_openings removes nothing)",
             lambda s: prepend_to_function(s, "_cut_openings", """
                 import numpy as _np_mut
                 return _np_mut.zeros(len(f), bool), {}
             """), first=("tests/test_standardize.py",)),
    Mutation("lips-swapped", "nfrtool/fit.py",
             "upper/lower lip swapped in the correspondence blendshapes are carried through",
             _swap_lips, first=("tests/test_stretch.py",)),
]


# --------------------------------------------------------------------------- running


def copy_tracked(dest: Path) -> None:
    files = subprocess.run(["git", "ls-files", "-z"], cwd=REPO, check=True, capture_output=True).stdout
    for rel in filter(None, files.decode().split("\0")):
        src = REPO / rel
        if src.is_file():
            (dest / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / rel)


def _env(copy: Path) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(copy) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env["CI"] = "true"
    env.setdefault("NFRTOOL_SHARED", str(REPO.parent / "shared"))
    env.pop("NFRTOOL_CACHE", None)  # tests/conftest.py makes a temporary one per session
    env.setdefault("OMP_NUM_THREADS", "2")
    return env


def check_import(copy: Path) -> None:
    out = subprocess.run([sys.executable, "-c", "import nfrtool; print(nfrtool.__file__)"], cwd=copy,
                         env=_env(copy), capture_output=True, text=True, check=True).stdout.strip()
    if not Path(out).resolve().is_relative_to(copy.resolve()):
        raise SystemExit(f"the copy's tests would import {out}, not the copy's nfrtool: aborting")


_FAILED = re.compile(r"^(?:FAILED|ERROR) (\S+)", re.M)


def run_tier(copy: Path, marker: str, paths: list[str], deselect: list[str], stop_first: bool,
             timeout: float) -> tuple[bool | None, list[str], float]:
    """(passed, failing test ids, seconds); passed None: timed out."""
    cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-m", marker, "-rfE", *paths]
    if stop_first:
        cmd.append("-x")
    for d in deselect:
        cmd += ["--deselect", d]
    t = time.perf_counter()
    try:
        r = subprocess.run(cmd, cwd=copy, env=_env(copy), capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return None, ["(timed out)"], time.perf_counter() - t
    dt = time.perf_counter() - t
    failed = _FAILED.findall(r.stdout)
    if r.returncode not in (0, 1, 5):  # 5: nothing collected
        failed = failed or [f"(pytest exit {r.returncode}: {r.stdout.strip().splitlines()[-1:]}{r.stderr[-300:]})"]
    return r.returncode in (0, 5), failed, dt


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--only", nargs="*", help="mutation names (default: all)")
    ap.add_argument("--quick", nargs="*", default=["tests"], help="paths for the quick tier (default: tests)")
    ap.add_argument("--slow", nargs="*", default=["tests"], help="paths for the slow tier (default: tests)")
    ap.add_argument("--no-baseline", action="store_true", help="skip the unmutated run")
    ap.add_argument("--deselect", nargs="*", default=[], help="test ids known to fail unmutated (with --no-baseline)")
    ap.add_argument("--quick-only", action="store_true", help="only the quick tier")
    ap.add_argument("--timeout", type=float, default=1800, help="seconds per pytest run")
    ap.add_argument("--list", action="store_true")
    ap.add_argument("--keep", action="store_true", help="keep the temporary copy")
    a = ap.parse_args(argv)
    chosen = [m for m in MUTATIONS if not a.only or m.name in a.only]
    if a.only and len(chosen) != len(a.only):
        raise SystemExit(f"unknown mutation among {a.only}; known: {[m.name for m in MUTATIONS]}")
    if a.list:
        for m in MUTATIONS:
            print(f"{m.name:24s} {m.path:32s} {m.what}")
        return 0
    tmp = Path(tempfile.mkdtemp(prefix="nfrtool-mutation-"))
    copy = tmp / "repo"
    copy_tracked(copy)
    check_import(copy)
    # every patch must apply before anything runs (a stale mutation is an error, not a pass)
    originals: dict[str, str] = {}
    patched: dict[str, str] = {}
    for m in chosen:
        p = copy / m.path
        if not p.exists():
            if m.optional:
                continue
            raise PatchError(f"{m.name}: {m.path} does not exist")
        originals[m.path] = p.read_text()
        try:
            patched[m.name] = m.patch(originals[m.path])
            compile(patched[m.name], m.path, "exec")
        except (PatchError, SyntaxError) as e:
            raise SystemExit(f"mutation {m.name}: cannot patch {m.path}: {e}") from None
    base_q: list[str] = list(a.deselect)
    base_s: list[str] = list(a.deselect)
    if not a.no_baseline:
        ok, fails, dt = run_tier(copy, "not slow", a.quick, [], False, a.timeout)
        base_q += fails
        print(f"baseline quick tier: {'pass' if ok else 'FAIL ' + ' '.join(fails)} ({dt:.0f} s)", flush=True)
        if not a.quick_only:
            ok, fails, dt = run_tier(copy, "slow", a.slow, [], False, a.timeout)
            base_s += fails
            print(f"baseline slow tier: {'pass' if ok else 'FAIL ' + ' '.join(fails)} ({dt:.0f} s)", flush=True)
    rows = []
    for m in chosen:
        if m.name not in patched:
            rows.append((m, "n/a", "n/a", f"{m.path} absent"))
            continue
        p = copy / m.path
        p.write_text(patched[m.name])
        try:
            ok_q, fq, dq = run_tier(copy, "not slow", [*m.first, *a.quick], base_q, True, a.timeout)
            quick = "yes" if ok_q is False else ("timeout" if ok_q is None else "no")
            full, first = quick, fq
            if ok_q and not a.quick_only:
                ok_s, fs, ds = run_tier(copy, "slow", a.slow, base_s, True, a.timeout)
                full = "yes" if ok_s is False else ("timeout" if ok_s is None else "NO")
                first = fs
            elif ok_q:
                full = "(not run)"
            print(f"{m.name}: quick {quick} ({dq:.0f} s), full {full}: {' '.join(first[:3])}", flush=True)
            rows.append((m, quick, full, ", ".join(first[:3]) or "-"))
        finally:
            p.write_text(originals[m.path])
    print("\n| mutation | caught by quick tier | caught by full suite | first failing tests |")
    print("|---|---|---|---|")
    for m, q, f, first in rows:
        print(f"| {m.name}: {m.what} | {q} | {f} | {first} |")
    applied = [r for r in rows if r[1] != "n/a"]
    caught = sum(r[2] == "yes" for r in applied)
    quick = sum(r[1] == "yes" for r in applied)
    print(f"\n{caught}/{len(applied)} caught by the full suite, {quick}/{len(applied)} by the quick tier")
    if not a.keep:
        shutil.rmtree(tmp, ignore_errors=True)
    else:
        print(f"copy kept in {copy}")
    return 0 if caught == len(applied) and 2 * quick >= len(applied) else 1


if __name__ == "__main__":
    sys.exit(main())
