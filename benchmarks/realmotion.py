"""Real (non-ICT) motion retargeted across topologies: more cases of the ``../shared/tools/realmotion.py``
kind, and the speed table of the ``transfer`` back end.

Run by hand (not a test; needs ../shared: the ARKit face mesh + its 51 artist targets, the Live Link
recordings, and pymeshlab):

    python benchmarks/realmotion.py WORK build [--frames 12]       # the cases below
    python benchmarks/realmotion.py WORK run [--method transfer] [--no-neutral] [--only case3]
    python benchmarks/realmotion.py WORK score                      # per case, overall, high / low motion apart
    python benchmarks/realmotion.py WORK speed [--frames 1000] [--vertices 10000] [--no-neutral]

Kind (as the shared tool): source = the ARKit face mesh driven by real Live Link frames through its
own targets (not ICT's); target = the same face with other proportions, in another triangulation;
reference = classical deformation transfer with the known correspondence (the shared tool's own
implementation, carried onto the new triangulation by barycentrics). Cases vary what the
maintainers' hold-out cases vary: the recording (ROM, angry / fearful / happy speech), the
proportion change (the tool's smooth change at several strengths, plus random smooth warps), and
the triangulation (quadric decimation at several ratios, isotropic remeshing, subdivision +
decimation to a denser mesh). ``run`` calls ``nfrtool retarget`` per case exactly as a user would
(with ``--source-neutral caseK/source_neutral.obj`` unless ``--no-neutral``).

``speed``: a ``--frames`` long sequence (the ROM recording, looped) onto a ``--vertices`` target;
preparation by step (standardization of source and target, correspondence, factorisation) and per
frame (Jacobians + map, Poisson solve, back to the user frame, OBJ write), wall and CPU seconds and
the machine's load average (the machine may be shared); with ``--no-neutral`` the source neutral
is estimated from the frames (one more preparation step) instead of given.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("NFRTOOL_SHARED", REPO.parent / "shared"))
sys.path.insert(0, str(SHARED / "tools"))

import realmotion as rm  # noqa: E402  (the shared measuring tool: reference DT, identity change)
from crosstopo import closest_on_mesh  # noqa: E402
from ictmesh import read_tri, write_obj  # noqa: E402

ARKIT = SHARED / "data" / "arkit"
#: (recording, identity change (strength, seed, extra random warp), remeshing (kind, ratio))
CASES = [
    ("alexdjulin_rom_3.csv", (1.0, 1, 0.0), ("decimate", 0.75)),   # the shared tool's case0
    ("alexdjulin_rom_3.csv", (0.6, 2, 0.0), ("decimate", 0.6)),    # the shared tool's case1
    ("neurosync_angry_164.csv", (1.4, 3, 0.0), ("decimate", 0.45)),
    ("neurosync_fearful_161.csv", (1.0, 4, 0.03), ("isotropic", 1.0)),
    ("neurosync_happy.csv", (0.8, 5, 0.04), ("subdivide", 0.5)),
    ("alexdjulin_rom_3.csv", (1.2, 6, 0.05), ("isotropic", 0.7)),
    ("neurosync_happy.csv", (1.6, 7, 0.02), ("decimate", 0.9)),
    ("neurosync_angry_164.csv", (0.5, 8, 0.05), ("subdivide", 0.35)),
]


def random_warp(v: np.ndarray, amount: float, seed: int) -> np.ndarray:
    """A smooth random change of shape: 6 Gaussian bumps of ``amount`` x the face's extent."""
    if amount <= 0:
        return v
    rng = np.random.default_rng(100 + seed)
    ext = v.max(0) - v.min(0)
    out = v.copy()
    for _ in range(6):
        c = v[rng.integers(len(v))]
        r = (0.15 + 0.15 * rng.random()) * ext.max()
        d = rng.normal(size=3)
        d *= amount * ext.max() / np.linalg.norm(d)
        out += np.exp(-((v - c) ** 2).sum(1) / r ** 2)[:, None] * d
    return out


def remesh(v, f, kind: str, ratio: float):
    """Another triangulation of (v, f): faces and, per new vertex, (triangle, bary) on (v, f)."""
    import pymeshlab

    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=v, face_matrix=f))
    if kind == "isotropic":
        e = np.linalg.norm(v[f[:, 1]] - v[f[:, 0]], axis=1).mean()
        ms.meshing_isotropic_explicit_remeshing(targetlen=pymeshlab.PureValue(float(e / ratio)), iterations=6)
    elif kind == "subdivide":
        ms.meshing_surface_subdivision_loop(iterations=1)
        ms.meshing_decimation_quadric_edge_collapse(targetfacenum=int(4 * len(f) * ratio), preserveboundary=True,
                                                    preservenormal=True, planarquadric=True)
    else:
        ms.meshing_decimation_quadric_edge_collapse(targetfacenum=int(len(f) * ratio), preserveboundary=True,
                                                    preservenormal=True, planarquadric=True)
    m = ms.current_mesh()
    nv, nf = m.vertex_matrix(), m.face_matrix()
    tri, bary = closest_on_mesh(v, f, nv)
    return nf, tri, bary


def build(work: Path, n_frames: int) -> None:
    v0, f0 = read_tri(rm.WILD / "arkit_reference_neutral.obj")
    names, D = rm.arkit_targets(v0)
    meta = []
    for ci, (rec, (strength, seed, extra), (kind, ratio)) in enumerate(CASES):
        case = work / f"case{ci}"
        (case / "src").mkdir(parents=True, exist_ok=True)
        (case / "ref").mkdir(exist_ok=True)
        W = rm.livelink_weights(ARKIT / rec, names)
        ids = rm.pick_frames(W, n_frames, seed)
        t0 = random_warp(rm.change_identity(v0, strength, seed), extra, seed)
        nf, tri, bary = remesh(t0, f0, kind, ratio)

        def on(x, tri=tri, bary=bary):
            return np.einsum("qk,qkj->qj", bary, x[f0[tri]])

        write_obj(case / "target.obj", on(t0), nf)
        write_obj(case / "source_neutral.obj", v0, f0)
        for i, fi in enumerate(ids):
            s1 = v0 + np.tensordot(W[fi], D, axes=1)
            write_obj(case / "src" / f"f{i:03d}.obj", s1, f0)
            write_obj(case / "ref" / f"f{i:03d}.obj", on(rm.deformation_transfer(v0, s1, t0, f0)), nf)
        meta.append({"case": case.name, "recording": rec, "strength": strength, "seed": seed, "warp": extra,
                     "remesh": kind, "ratio": ratio, "target_vertices": int(len(on(t0))), "frames": ids.tolist()})
        print(f"{case.name}: {rec}, strength {strength}, warp {extra}, {kind} {ratio}: {len(on(t0))} vertices")
    (work / "meta.json").write_text(json.dumps(meta, indent=1))


def run(work: Path, method: str, neutral: bool, only: str | None) -> None:
    exe = Path(sys.executable).parent / "nfrtool"
    for case in sorted(p for p in work.glob("case*") if p.is_dir()):
        if only and case.name != only:
            continue
        cmd = [str(exe), "-q", "retarget", str(case / "src"), str(case / "target.obj"), "-o", str(case / "out"),
               "--method", method]
        if neutral:
            cmd += ["--source-neutral", str(case / "source_neutral.obj")]
        t = time.perf_counter()
        r = subprocess.run(cmd)
        print(f"{case.name}: {time.perf_counter() - t:.1f} s" + ("" if r.returncode == 0 else f" FAILED (exit {r.returncode})"))


#: mm: a case whose source moves less than this on average (mean vertex distance from its neutral over
#: the frames) is low-motion (speech: about 1 mm): a small error in an estimated neutral dominates there,
#: so those cases are summarised on their own
LOW_MOTION_MM = 2.0


def source_motion_mm(case: Path) -> float:
    """Mean distance (mm; the ARKit face mesh is in metres) of the case's source vertices from its neutral."""
    v0, _ = read_tri(case / "source_neutral.obj")
    d = [np.linalg.norm(read_tri(p)[0] - v0, axis=1).mean() for p in sorted((case / "src").glob("*.obj"))]
    return 1000.0 * float(np.mean(d)) if d else 0.0


def score(work: Path) -> dict:
    """Per case: relative error mean and worst frame (1.0 = doing nothing), the source's motion (mm);
    then all cases, and the high- and low-motion cases (:data:`LOW_MOTION_MM`) apart. Also written to
    WORK/score.json."""
    res = {}
    for case in sorted(p for p in work.glob("case*") if p.is_dir()):
        t0, _ = read_tri(case / "target.obj")
        rel = []
        for r in sorted((case / "ref").glob("*.obj")):
            o = case / "out" / r.name
            if not o.exists():
                break
            ref, _ = read_tri(r)
            out, _ = read_tri(o)
            rel.append(np.linalg.norm(out - ref, axis=1).sum() / max(np.linalg.norm(ref - t0, axis=1).sum(), 1e-12))
        if rel:
            mm = source_motion_mm(case)
            res[case.name] = {"mean": float(np.mean(rel)), "worst": float(np.max(rel)), "motion_mm": mm,
                              "low_motion": bool(mm < LOW_MOTION_MM)}
            print(f"{case.name}: relative error mean {np.mean(rel):.3f}, worst {np.max(rel):.3f} "
                  f"(source motion {mm:.2f} mm{', low' if mm < LOW_MOTION_MM else ''})")
    groups = {"all cases": list(res.values()), "high-motion cases": [v for v in res.values() if not v["low_motion"]],
              f"low-motion cases (< {LOW_MOTION_MM:g} mm)": [v for v in res.values() if v["low_motion"]]}
    summary = {}
    for name, g in groups.items():
        if g:
            m = [v["mean"] for v in g]
            summary[name] = {"cases": len(g), "mean": float(np.mean(m)), "worst_case_mean": float(np.max(m)),
                             "worst_frame": float(max(v["worst"] for v in g))}
            print(f"{name} ({len(g)}): mean {np.mean(m):.3f}, worst case mean {np.max(m):.3f}, "
                  f"worst frame {summary[name]['worst_frame']:.3f} (doing nothing = 1.000)")
    if res:
        (work / "score.json").write_text(json.dumps({"cases": res, "summary": summary}, indent=1))
    return res


def speed(work: Path, n_frames: int, n_vertices: int, estimate: bool = False) -> dict:
    """The speed table (see the module docstring); ``estimate``: the source neutral is estimated
    from the frames (``retarget`` without ``--source-neutral``) instead of given."""
    import pymeshlab

    from nfrtool.backends.transfer import TransferBackend, TransferParams, transfer_frames
    from nfrtool.exchange.mesh import Mesh, write_mesh
    from nfrtool.geometry.poisson import EdgeSolver, PoissonSolver
    from nfrtool.jobs.retarget import prepare, prepare_sequence
    from nfrtool.rigfit.correspond import correspond

    work.mkdir(parents=True, exist_ok=True)
    v0, f0 = read_tri(rm.WILD / "arkit_reference_neutral.obj")
    names, D = rm.arkit_targets(v0)
    W = rm.livelink_weights(ARKIT / "alexdjulin_rom_3.csv", names)
    W = W[np.arange(n_frames) % len(W)]
    frames = v0[None] + np.einsum("nk,kvd->nvd", W, D)
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=rm.change_identity(v0, 1.0, 1), face_matrix=f0))
    ms.meshing_surface_subdivision_loop(iterations=3)
    ms.meshing_decimation_quadric_edge_collapse(targetfacenum=2 * n_vertices, preserveboundary=True,
                                                preservenormal=True, planarquadric=True)
    tv, tf = ms.current_mesh().vertex_matrix(), ms.current_mesh().face_matrix()
    tgt = Mesh(np.asarray(tv, np.float64), np.asarray(tf, np.int64))
    src = Mesh(frames[0], f0)
    os.environ["NFRTOOL_NO_FIT_CACHE"] = "1"  # cold: nothing reused
    rows: dict[str, tuple[float, float]] = {}

    def timed(name, fn):
        w, c = time.perf_counter(), time.process_time()
        out = fn()
        rows[name] = (time.perf_counter() - w, time.process_time() - c)
        return out

    load0 = os.getloadavg()
    sp, canon = timed("standardize source (first frame) + map frames", lambda: prepare_sequence(src, frames, True, "auto", None))
    est_row = "estimate the source neutral (rig fits of the frames)"
    neutral = timed(est_row, lambda: TransferBackend().estimate_neutral(canon, sp.faces)) if estimate \
        else sp.to_canonical(v0)
    tp = timed("standardize target", lambda: prepare(tgt, True, "auto", None))
    dc = timed("correspondence (registration + maps)", lambda: correspond(neutral, sp.faces, tp.vertices, tp.faces))
    solver_cls = EdgeSolver if TransferParams().solver == "edges" else PoissonSolver  # what the back end uses
    solver = timed("Poisson factorisation", lambda: solver_cls(tp.vertices, tp.faces))
    tim: dict = {}
    X = timed("transfer all frames (Jacobians, map, solve)",
              lambda: transfer_frames(neutral, canon, sp.faces, dc, solver, tp.vertices, batch=32, progress=False,
                                      timings=tim))
    user = timed("back to the user frame", lambda: tp.to_user(X))
    out = work / "speed_out"
    timed("write 20 OBJ frames", lambda: [write_mesh(out / f"f{i:04d}.obj", tgt.with_vertices(user[i])) for i in range(20)])
    load1 = os.getloadavg()
    prep = ["standardize source (first frame) + map frames", "standardize target", "correspondence (registration + maps)",
            "Poisson factorisation"] + ([est_row] if estimate else [])
    print(f"speed: {n_frames} frames of the ARKit face mesh ({len(v0)} vertices) onto a {len(tv)}-vertex target; "
          f"load average {load0[0]:.1f} -> {load1[0]:.1f} on {os.cpu_count()} cores")
    print(f"{'step':52s} {'wall s':>9s} {'cpu s':>9s}")
    for k, (w, c) in rows.items():
        print(f"{k:52s} {w:9.3f} {c:9.3f}")
    pw = sum(rows[k][0] for k in prep)
    pc = sum(rows[k][1] for k in prep)
    fw = rows["transfer all frames (Jacobians, map, solve)"][0] + rows["back to the user frame"][0]
    wr = rows["write 20 OBJ frames"][0] / 20
    print(f"preparation {pw:.1f} s wall ({pc:.1f} s cpu); per frame {1000 * fw / n_frames:.1f} ms "
          f"(+ {1000 * wr:.1f} ms to write an OBJ), Poisson share {100 * tim['poisson_s'] / max(fw, 1e-9):.0f} %")
    return {"rows": rows, "preparation_s": pw, "per_frame_ms": 1000 * fw / n_frames, "write_ms": 1000 * wr,
            "poisson_share": tim["poisson_s"] / max(fw, 1e-9), "target_vertices": len(tv), "load": [load0, load1]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("work", type=Path)
    ap.add_argument("what", choices=["build", "run", "score", "speed"])
    ap.add_argument("--frames", type=int, default=None)
    ap.add_argument("--vertices", type=int, default=10000)
    ap.add_argument("--method", default="transfer")
    ap.add_argument("--no-neutral", action="store_true")
    ap.add_argument("--only", default=None)
    a = ap.parse_args()
    if a.what == "build":
        build(a.work, a.frames or 12)
    elif a.what == "run":
        run(a.work, a.method, not a.no_neutral, a.only)
    elif a.what == "score":
        score(a.work)
    else:
        res = speed(a.work, a.frames or 1000, a.vertices, estimate=a.no_neutral)
        (a.work / "speed.json").write_text(json.dumps(res, indent=1, default=str))


if __name__ == "__main__":
    main()
