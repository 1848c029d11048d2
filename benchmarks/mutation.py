"""Mutation check: does the test suite fail when the product breaks?

Run by hand (CPU-heavy: one quick-tier run per mutation, plus the slow tier where the quick one passes):

    python benchmarks/mutation.py                       # every mutation, quick tier then the slow tier
    python benchmarks/mutation.py --only poisson-zeros  # one mutation
    python benchmarks/mutation.py --slow tests/test_e2e.py tests/test_fit.py   # a named slow subset
    python benchmarks/mutation.py --list                # the mutations and where they apply
    python benchmarks/mutation.py --all-tests           # every mutation against the whole suite (slow)

The repository's tracked files (``git ls-files``) are copied to a temporary folder; each mutation is
a textual source patch located by function name through :mod:`ast` (so it survives refactoring: a
target that is not found is an error, never a silent no-op), applied to the copy, and the copy's
tests are run with ``PYTHONPATH`` pointing at it (checked: the copy's ``nfrtool`` is the one
imported) and ``CI=true`` (missing data fails instead of skipping). Tiers: ``pytest -m "not slow"``
(quick), then, if that passed, ``pytest -m slow`` (the rest of the full suite, or the ``--slow``
subset). A mutation that names its test files (``tests``) runs only those in both tiers (the default;
``--all-tests`` runs --quick/--slow); each failure is then confirmed by running the failing test on the
unmutated source (a test failing there too is deselected, not counted as a catch). With ``--all-tests``
the tests that already fail without a mutation (the baseline, run first) are deselected.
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


def replace_in_function(src: str, qualname: str, old: str, new: str) -> str:
    """``old`` (exactly once in the body of ``qualname``) replaced by ``new``."""
    fn = _find_function(ast.parse(src), qualname)
    lines = src.splitlines(keepends=True)
    a, b = fn.lineno - 1, fn.end_lineno
    body = "".join(lines[a:b])
    if body.count(old) != 1:
        raise PatchError(f"{qualname}: {old!r} found {body.count(old)} times (want 1)")
    return "".join(lines[:a]) + body.replace(old, new) + "".join(lines[b:])


def replace_in(qualname: str, old: str, new: str):
    """A patch replacing ``old`` in ``qualname`` or, where a refactoring moved that code out of it
    (functions split by concern), at its one occurrence in the module (still exactly once)."""
    def patch(src: str) -> str:
        try:
            return replace_in_function(src, qualname, old, new)
        except PatchError as exc:
            if src.count(old) != 1:
                raise PatchError(f"{exc}; in the module {src.count(old)} times") from None
            return src.replace(old, new)
    return patch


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
    tests: tuple[str, ...] = ()  # the test files that concern it (both tiers run only these, unless --all-tests)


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
    Mutation("rig-deform-unchanged", "nfrtool/backends/common.py",
             "rig back end: RigTarget.deform returns the unchanged target",
             lambda s: prepend_to_function(s, "RigTarget.deform", _UNCHANGED_TARGET),
             first=("tests/test_retarget.py::test_rig_target_deform_is_linear_in_the_deltas",),
             tests=("tests/test_retarget.py",)),
    Mutation("nfr-deform-unchanged", "nfrtool/backends/nfr.py",
             "nfr back end: NFRTarget.deform returns the unchanged target",
             lambda s: prepend_to_function(s, "NFRTarget.deform", _UNCHANGED_TARGET),
             first=("tests/test_retarget.py::test_rig_zero_weights_is_neutral",), tests=("tests/test_retarget.py",)),
    Mutation("transfer-unchanged", "nfrtool/backends/transfer.py",
             "deformation-transfer back end: transfer_frames returns the unchanged target",
             lambda s: prepend_to_function(s, "transfer_frames", """
                 import numpy as _np_mut
                 _t = _np_mut.asarray(tgt_vertices, float)
                 return _np_mut.broadcast_to(_t, (len(src_frames), *_t.shape)).copy()
             """), optional=True, tests=("tests/test_backend_transfer.py",)),
    Mutation("poisson-zeros", "nfrtool/geometry/poisson.py",
             "PoissonSolver.solve returns zeros",
             lambda s: prepend_to_function(s, "PoissonSolver.solve", """
                 import numpy as _np_mut
                 _J = _np_mut.asarray(J)
                 return _np_mut.zeros((self.n_vertices, 3) if _J.ndim == 3 else (_J.shape[0], self.n_vertices, 3))
             """), tests=("tests/test_geometry.py",)),
    Mutation("no-eye-mouth-cut", "nfrtool/standardize/cut.py",
             "standardization skips the eye/mouth cut (cut_openings removes nothing)",
             lambda s: prepend_to_function(s, "cut_openings", """
                 import numpy as _np_mut
                 return _np_mut.zeros(len(f), bool), {}
             """), tests=("tests/test_standardize.py",)),
    Mutation("lips-swapped", "nfrtool/rigfit/blendshapes.py",
             "upper/lower lip swapped in the correspondence blendshapes are carried through",
             _swap_lips, tests=("tests/test_stretch.py",)),
    # --- issue 20: what got past every test, and more (exchange formats, commands, frames, standardization)
    Mutation("livelink-by-position", "nfrtool/exchange/weights.py",
             "Live Link CSV: blendshape columns read by position (standard order) instead of by header",
             replace_in("read_livelink", "    tc = lower.index",
                        "    arkit_cols = [(2 + j, h) for j, h in enumerate(ARKIT_NAMES)][:len(arkit_cols)]\n    tc = lower.index"),
             tests=("tests/test_aus.py", "tests/test_retarget.py")),
    Mutation("usd-time-shift", "nfrtool/exchange/usd.py",
             "USD animation: every time sample one frame late (code i+1)",
             replace_in("write_usd", "Usd.TimeCode(i))", "Usd.TimeCode(i + 1))"),
             tests=("tests/test_usd.py", "tests/test_retarget.py")),
    Mutation("usd-meters-per-unit", "nfrtool/exchange/usd.py",
             "USD: metersPerUnit always 0.01, whatever the unit",
             replace_in("write_usd", "float(unit_m) if unit_m else 0.01", "0.01"),
             tests=("tests/test_usd.py", "tests/test_retarget.py")),
    Mutation("glb-time-shift", "nfrtool/exchange/gltf.py",
             "glTF animation: sampler times start one frame late",
             replace_in("write_glb", "times = np.arange(len(a), dtype=np.float64) / fps",
                        "times = (np.arange(len(a), dtype=np.float64) + 1) / fps"),
             tests=("tests/test_gltf.py", "tests/test_retarget.py")),
    Mutation("glb-bounds-half", "nfrtool/exchange/gltf.py",
             "glTF: accessor min/max computed over the first half of the data only",
             lambda s: prepend_to_function(s, "_Builder._minmax", "arr = arr[: max(1, len(arr) // 2)]"),
             tests=("tests/test_gltf.py",)),
    Mutation("glb-names-reversed", "nfrtool/exchange/gltf.py",
             "glTF: morph target names written in reverse order",
             replace_in("write_glb", '"extras": {"targetNames": list(names)}', '"extras": {"targetNames": list(names)[::-1]}'),
             tests=("tests/test_gltf.py", "tests/test_retarget.py")),
    Mutation("glb-no-node-scale", "nfrtool/exchange/gltf.py",
             "glTF: the node's unit scale dropped (a cm face 100x too large)",
             replace_in("write_glb", 'node["scale"] = [float(unit_m)] * 3', 'pass'),
             tests=("tests/test_gltf.py", "tests/test_retarget.py")),
    Mutation("commands-unit-metre", "nfrtool/jobs/retarget.py",
             "rig/animate/blendshapes/retarget pass unit_m=1.0 to the GLB/USD writers",
             replace_in("_write_rig", "unit_m=UNIT_TO_CM[unit] / 100.0 if unit in UNIT_TO_CM else None", "unit_m=1.0"),
             tests=("tests/test_retarget.py",)),
    Mutation("encode-extended-swap", "nfrtool/jobs/retarget.py",
             "encode --extended: the named and the extra columns swapped",
             replace_in("encode", "write_weights(out, z[:, :N_AU], frames=[p.stem for p in paths], extra=z[:, N_AU:] if extended else None,",
                        "write_weights(out, z[:, -N_AU:] if extended else z[:, :N_AU], frames=[p.stem for p in paths], "
                        "extra=z[:, :CODE_SIZE - N_AU] if extended else None,"),
             tests=("tests/test_retarget.py",)),
    Mutation("arkit-pairs-left-only", "nfrtool/exchange/names.py",
             "ICT -> ARKit weights: a pair (browInnerUp, cheekPuff) takes its left weight, not the mean",
             replace_in("ict_to_arkit", "np.mean([w[:, AU_INDEX[t]] for t in targets], axis=0)", "w[:, AU_INDEX[targets[0]]]"),
             tests=("tests/test_aus.py", "tests/test_retarget.py")),
    Mutation("pose-rival-worst", "nfrtool/standardize/pose.py",
             "pose confidence: margin over the worst other orientation instead of the best rival",
             replace_in("pose_confidence", "other = min(others, key=lambda c: c.score)", "other = max(others, key=lambda c: c.score)"),
             first=("tests/test_standardize.py::test_pose_confidence_margin_uses_the_best_rival",), tests=("tests/test_standardize.py",)),
    Mutation("pose-rival-same-orientation", "nfrtool/standardize/pose.py",
             "pose confidence: a near copy of the best pose counts as the rival (no angle test)",
             replace_in("pose_confidence", "if c is not best and _rot_angle(c.R, best.R) > params.other_pose_deg]",
                        "if c is not best]"),
             first=("tests/test_standardize.py::test_pose_confidence_margin_uses_the_best_rival",), tests=("tests/test_standardize.py",)),
    Mutation("neutral-first-frame", "nfrtool/backends/common.py",
             "transfer: estimate_neutral returns the first frame",
             lambda s: prepend_to_function(s, "estimate_neutral", """
                 import numpy as _np_mut
                 _F = _np_mut.asarray(frames, float)
                 return _F[0].copy(), {"frames": len(_F), "frame_ids": _np_mut.arange(len(_F)), "weights": None,
                                       "weights_sum_mean": 0.0, "rig_residual_cm": float("inf"),
                                       "still_frames": _np_mut.arange(1)}
             """), first=("tests/test_backend_transfer.py::test_estimate_neutral_known_answer",), tests=("tests/test_backend_transfer.py",)),
    Mutation("neutral-mean-frame", "nfrtool/backends/common.py",
             "transfer: estimate_neutral returns the mean frame",
             lambda s: prepend_to_function(s, "estimate_neutral", """
                 import numpy as _np_mut
                 _F = _np_mut.asarray(frames, float)
                 return _F.mean(axis=0), {"frames": len(_F), "frame_ids": _np_mut.arange(len(_F)), "weights": None,
                                          "weights_sum_mean": 0.0, "rig_residual_cm": float("inf"),
                                          "still_frames": _np_mut.arange(1)}
             """), first=("tests/test_backend_transfer.py::test_estimate_neutral_known_answer",), tests=("tests/test_backend_transfer.py",)),
    Mutation("frame-to-user-forward", "nfrtool/geometry/align.py",
             "the canonical->user map (apply_matrix_inverse: CanonicalFrame.to_user, StandardizeReport.to_user, "
             "the demo) applies the user->canonical matrix again instead of its inverse",
             replace_in("apply_matrix_inverse", "@ np.linalg.inv(A).T", "@ A.T"),
             tests=("tests/test_geometry.py", "tests/test_retarget.py")),
    Mutation("frame-to-canonical-no-shift", "nfrtool/geometry/align.py",
             "the user->canonical map (apply_matrix: CanonicalFrame.to_canonical, StandardizeReport.transform) "
             "drops the translation",
             replace_in("apply_matrix", "@ M[:3, :3].T + M[:3, 3]", "@ M[:3, :3].T"),
             tests=("tests/test_geometry.py", "tests/test_retarget.py")),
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


def unmutated_failures(copy: Path, path: str, original: str, mutated: str, ids: list[str],
                       timeout: float) -> list[str]:
    """Of the test ids that failed under a mutation, those that also fail without it (a broken
    baseline, not a catch): the source is restored for the check, then mutated again."""
    ids = [i for i in ids if "::" in i]
    if not ids:
        return []
    p = copy / path
    p.write_text(original)
    try:
        _, fails, _ = run_tier(copy, "slow or not slow", ids, [], False, timeout)
    finally:
        p.write_text(mutated)
    return [i for i in ids if i in fails]


def run_confirmed(copy: Path, m: Mutation, original: str, mutated: str, marker: str, paths: list[str],
                  deselect: list[str], timeout: float) -> tuple[bool | None, list[str], float]:
    """``run_tier`` (stopping at the first failure), confirming each failure is the mutation's:
    a failing test that also fails unmutated is deselected and the tier runs on."""
    deselect, total = list(deselect), 0.0
    for _ in range(4):
        ok, fails, dt = run_tier(copy, marker, paths, deselect, True, timeout)
        total += dt
        if ok is not False:
            return ok, fails, total
        broken = unmutated_failures(copy, m.path, original, mutated, fails, timeout)
        if not broken or set(broken) != set(i for i in fails if "::" in i):
            return False, [f for f in fails if f not in broken], total
        deselect += broken
        print(f"  {m.name}: {' '.join(broken)} fail(s) without the mutation too: deselected", flush=True)
    return ok, fails, total


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--only", nargs="*", help="mutation names (default: all)")
    ap.add_argument("--quick", nargs="*", default=["tests"], help="paths for the quick tier (default: tests)")
    ap.add_argument("--slow", nargs="*", default=["tests"], help="paths for the slow tier (default: tests)")
    ap.add_argument("--no-baseline", action="store_true", help="skip the unmutated run")
    ap.add_argument("--deselect", nargs="*", default=[], help="test ids known to fail unmutated (with --no-baseline)")
    ap.add_argument("--quick-only", action="store_true", help="only the quick tier")
    ap.add_argument("--timeout", type=float, default=1800, help="seconds per pytest run")
    ap.add_argument("--all-tests", action="store_true",
                    help="every mutation runs --quick/--slow (default: its own test files where it names them)")
    ap.add_argument("--list", action="store_true")
    ap.add_argument("--keep", action="store_true", help="keep the temporary copy")
    a = ap.parse_args(argv)
    chosen = [m for m in MUTATIONS if not a.only or m.name in a.only]
    if a.only and len(chosen) != len(a.only):
        raise SystemExit(f"unknown mutation among {a.only}; known: {[m.name for m in MUTATIONS]}")
    if a.list:
        for m in MUTATIONS:
            print(f"{m.name:28s} {m.path:34s} {m.what}  [{' '.join(m.tests) or 'all tests'}]")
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
    focused = not a.all_tests and all(m.tests for m in chosen)
    if not a.no_baseline and not focused:  # focused: each failure is confirmed unmutated instead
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
            quick_paths = [*m.first, *m.tests] if m.tests and not a.all_tests else [*m.first, *a.quick]
            slow_paths = list(m.tests) if m.tests and not a.all_tests else a.slow
            ok_q, fq, dq = run_confirmed(copy, m, originals[m.path], patched[m.name], "not slow", quick_paths,
                                         base_q, a.timeout)
            quick = "yes" if ok_q is False else ("timeout" if ok_q is None else "no")
            full, first = quick, fq
            if ok_q and not a.quick_only:
                ok_s, fs, ds = run_confirmed(copy, m, originals[m.path], patched[m.name], "slow", slow_paths,
                                             base_s, a.timeout)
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
