"""End-to-end result tests of the DEFAULT path, through the CLI, on real shared meshes.

``--method auto`` with standardization on and the ICT FaceKit passed explicitly (``--facekit``): what a
user runs. Every test asserts numbers against ground truth or an independent reference:

* crosstopo-style: an ICT test identity posed by real ARKit frames, retargeted onto another test identity
  in another triangulation; truth = the target identity posed by the same frames (mm);
* realmotion-style: the ARKit face mesh driven by Live Link frames through its artist's own targets,
  retargeted onto a re-proportioned, retriangulated copy; reference = deformation transfer with the known
  correspondence (written here), score 1.0 = doing nothing;
* ``blendshapes`` of the ARKit face mesh against its artist targets (median relative error);
* ``encode`` against the known weights; ``rig`` / ``animate`` against the ICT rig's own answer on an ICT head.

References and truth are computed here, independently of nfrtool's geometry (own Live Link reader, own
deformation transfer); only the case building borrows nfrtool's ICT loader and closest points.
Bounds: the measured value is written beside each (a bound no looser than ~2x it).
"""
from __future__ import annotations

import csv
import json
import zipfile
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from click.testing import CliRunner

from nfrtool.cli import cli
from nfrtool.exchange.mesh import read_mesh, write_mesh

pytestmark = [pytest.mark.slow, pytest.mark.facekit]

TEST_IDENTITIES = (92, 96, 93)  # ICT modes 090-099 are never used for training


# --------------------------------------------------------------------------- helpers


def _run(*args) -> dict:
    """Run the CLI (``--quiet``), assert success, return the ``--json`` report when asked for."""
    r = CliRunner().invoke(cli, ["--quiet", *map(str, args)])
    assert r.exit_code == 0, r.output
    if "--json" in args:
        return json.loads(Path(args[list(args).index("--json") + 1]).read_text())
    return {}


def _norm(s: str) -> str:
    return s.lower().replace("_", "")


def livelink_to_ict(path: Path, ict_names) -> np.ndarray:
    """Live Link CSV (N, 52 ARKit columns) -> (N, len(ict_names)) weights, written here independently:
    ``eyeBlink_L`` <- ``EyeBlinkLeft``; ``browInnerUp_L``/``_R`` <- ``BrowInnerUp``; others by name."""
    rows = list(csv.reader(open(path, newline="")))
    col = {_norm(h): i for i, h in enumerate(rows[0])}
    idx = []
    for n in ict_names:
        base, side = (n[:-2], n[-1]) if n[-2:] in ("_L", "_R") else (n, "")
        cands = [_norm(base) + {"L": "left", "R": "right", "": ""}[side], _norm(base)]
        idx.append(next((col[c] for c in cands if c in col), None))
    W = np.zeros((len(rows) - 1, len(ict_names)))
    for r, row in enumerate(rows[1:]):
        for j, i in enumerate(idx):
            if i is not None and i < len(row) and row[i]:
                W[r, j] = float(row[i])
    return np.clip(W, 0, 1)


def active_frames(W: np.ndarray, n: int) -> np.ndarray:
    """n frames from the most active third of a recording (as ../shared/tools/crosstopo.py)."""
    order = np.argsort(-W.sum(1))
    return np.sort(order[np.linspace(0, len(order) // 3, n).astype(int)])


def resample(v: np.ndarray, f: np.ndarray, n_faces: int):
    """A new triangulation of surface (v, f) (quadric decimation) -> faces, and (tri, bary) on (v, f)."""
    import pymeshlab

    from nfrtool.geometry.proximity import closest_points

    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(v, f))
    ms.meshing_decimation_quadric_edge_collapse(targetfacenum=int(n_faces), preserveboundary=True,
                                                preservenormal=True, planarquadric=True)
    m = ms.current_mesh()
    c = closest_points(v, f, m.vertex_matrix().astype(np.float64))
    return m.face_matrix().astype(np.int64), c.triangle, c.bary


def carry(posed: np.ndarray, f: np.ndarray, tri: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """Positions (…, V, 3) on the old triangulation -> the resampled one."""
    return np.einsum("nk,...nkd->...nd", bary, posed[..., f[tri], :])


def centred_mm(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per-vertex distance (mm) between cm meshes after removing each one's mean (crosstopo's score)."""
    return 10 * np.linalg.norm((a - a.mean(0)) - (b - b.mean(0)), axis=-1)


def _frame_gradients(v, f):
    e1, e2 = v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]
    n = np.cross(e1, e2)
    n /= np.sqrt(np.linalg.norm(n, axis=1, keepdims=True)) + 1e-30
    return np.stack([e1, e2, n], axis=2)


def deformation_transfer(src0, src1, tgt0, f):
    """Sumner & Popovic 2004 with a known (identity) correspondence, same topology (independent of nfrtool)."""
    S = _frame_gradients(src1, f) @ np.linalg.inv(_frame_gradients(src0, f))
    nF, nV = len(f), len(tgt0)
    area = 0.5 * np.linalg.norm(np.cross(tgt0[f[:, 1]] - tgt0[f[:, 0]], tgt0[f[:, 2]] - tgt0[f[:, 0]]), axis=1)
    w = np.sqrt(area / area.mean())
    rows, cols, vals, rhs = [], [], [], []
    for k, (a, b) in enumerate(((0, 1), (1, 2), (2, 0))):
        ids = np.arange(nF) + k * nF
        rows += [ids, ids]
        cols += [f[:, b], f[:, a]]
        vals += [w, -w]
        rhs.append(w[:, None] * np.einsum("fij,fj->fi", S, tgt0[f[:, b]] - tgt0[f[:, a]]))
    A = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(3 * nF, nV))
    x = spla.splu((A.T @ A).tocsc() + sp.identity(nV, format="csc") * 1e-10).solve(A.T @ np.concatenate(rhs))
    return x + (tgt0.mean(0) + (src1.mean(0) - src0.mean(0)) - x.mean(0))


def change_identity(v: np.ndarray, strength: float = 1.0) -> np.ndarray:
    """A smooth change of face proportions (../shared/tools/realmotion.py): wider jaw, narrower forehead,
    longer nose, fuller cheeks, longer face."""
    c, ext = v.mean(0), v.max(0) - v.min(0)
    x = (v - c) / ext
    out, s = v.copy(), strength
    out[:, 0] += s * ext[0] * (0.08 * x[:, 0] * np.clip(-x[:, 1] * 2, 0, 1))
    out[:, 0] -= s * ext[0] * (0.06 * x[:, 0] * np.clip(x[:, 1] * 2, 0, 1))
    nose = np.exp(-((x[:, 0] / 0.08) ** 2 + (x[:, 1] / 0.12) ** 2))
    out[:, 2] += s * ext[2] * 0.10 * nose * np.clip(x[:, 2] * 4, 0, 1)
    for side in (-1, 1):
        out[:, 2] += s * ext[2] * 0.05 * np.exp(-(((x[:, 0] - side * 0.25) / 0.12) ** 2 + ((x[:, 1] + 0.05) / 0.12) ** 2))
    out[:, 1] *= 1 + s * 0.06
    return out


def arkit_artist_targets(wild: Path, neutral: np.ndarray) -> dict[str, np.ndarray]:
    """ARKit shape name (``jawOpen``) -> (V, 3) artist displacement on the ARKit face mesh."""
    out = {}
    with zipfile.ZipFile(wild / "arkit_reference_blendshapes.zip") as z:
        for n in sorted(z.namelist()):
            if n.endswith(".obj") and "neutral" not in n.lower():
                txt = z.read(n).decode()
                v = np.array([[float(x) for x in ln.split()[1:4]] for ln in txt.splitlines() if ln.startswith("v ")])
                out[Path(n).stem] = v - neutral
    return out


def arkit_key(name: str) -> str:
    """ICT ``mouthSmile_L`` / ARKit ``mouthSmileLeft`` -> one key (``mouthsmileleft``)."""
    if name.endswith("_L"):
        name = name[:-2] + "Left"
    elif name.endswith("_R"):
        name = name[:-2] + "Right"
    return name.lower()


# --------------------------------------------------------------------------- shared cases


#: bounds of the realmotion-style case (~2x measured; 1.0 = doing nothing)
REALMOTION_NO_NEUTRAL = 0.7  # measured 0.439 (worst frame 0.557; 4 frames: too few for the hull step; the rig back end: 0.585)
REALMOTION_WITH_NEUTRAL = 0.08  # measured 0.041 (worst frame 0.044), cosine 0.999


@pytest.fixture(scope="module")
def ict(facekit_dir):
    from nfrtool.faces.ict import load_rig, make_template

    full = load_rig(facekit_dir, progress=False)
    return full, full.restrict(make_template(full, "high"))


def _one_hot(k: int) -> np.ndarray:
    w = np.zeros(100)
    w[k] = 1.0
    return w


@pytest.fixture(scope="module")
def crosstopo(ict, arkit_csv, tmp_path_factory):
    """ICT identity 92 posed by 4 real ARKit frames on a 7k-face triangulation -> identity 96 on a 10k one."""
    full, high = ict
    d = tmp_path_factory.mktemp("crosstopo")
    W = livelink_to_ict(arkit_csv, full.names)
    W = W[active_frames(W, 4)]
    a, b = TEST_IDENTITIES[:2]
    f1, t1, b1 = resample(high.evaluate(_one_hot(a)), high.faces, 7000)
    f2, t2, b2 = resample(high.evaluate(_one_hot(b)), high.faces, 10000)
    src = carry(high.evaluate(np.tile(_one_hot(a), (len(W), 1)), W), high.faces, t1, b1)
    gt = carry(high.evaluate(np.tile(_one_hot(b), (len(W), 1)), W), high.faces, t2, b2)
    tgt = carry(high.evaluate(_one_hot(b)), high.faces, t2, b2)
    for j in range(len(W)):
        write_mesh(d / "src" / f"frame{j:03d}.obj", vertices=src[j], faces=f1)
    write_mesh(d / "target.obj", vertices=tgt, faces=f2)
    return d, W, gt, tgt


@pytest.fixture(scope="module")
def arkit_face(wild_dir):
    m = read_mesh(wild_dir / "arkit_reference_neutral.obj")
    return m, arkit_artist_targets(wild_dir, m.vertices)


# --------------------------------------------------------------------------- retarget / encode


def test_retarget_crosstopo_default_path(crosstopo, facekit_dir):
    d, W, gt, tgt = crosstopo
    rep = _run("retarget", d / "src", d / "target.obj", "-o", d / "out", "--facekit", facekit_dir,
               "--codes", d / "codes.csv", "--json", d / "r.json")
    # auto runs the transfer back end for retarget; ICT-made motion is recognised and carried by the rig's weights
    assert rep["method"] == "transfer" and rep["motion"] == "rig weights" and rep["written"] == len(W)
    assert rep["source_standardization"]["standardized"] and rep["target_standardization"]["standardized"]
    err, nothing = [], []
    for j in range(len(W)):
        out = read_mesh(d / "out" / f"frame{j:03d}.obj")
        assert out.n_vertices == len(tgt)
        err.append(centred_mm(out.vertices, gt[j]))
        nothing.append(centred_mm(tgt, gt[j]))
    err, nothing = np.concatenate(err), np.concatenate(nothing)
    codes = np.loadtxt(d / "codes.csv", delimiter=",", skiprows=1, usecols=range(1, 54), ndmin=2)
    assert np.abs(codes - W).mean() < 0.0015, np.abs(codes - W).mean()  # measured 0.00074 (zeros: 0.18)
    print(f"crosstopo: mean {err.mean():.4f} mm, median {np.median(err):.4f}, p90 {np.percentile(err, 90):.4f}; "
          f"doing nothing {nothing.mean():.3f}")
    # measured 03:58 UTC (02:50: mean 0.108, median 0.043, p90 0.070 before the fit improved)
    assert nothing.mean() > 1.5  # the frames really move the face (measured 3.0 mm)
    assert err.mean() < 0.05, err.mean()  # measured 0.024 mm (README, 12 frames x 3 pairs: 0.031)
    assert np.median(err) < 0.009, np.median(err)  # measured 0.0044 mm
    assert np.percentile(err, 90) < 0.035, np.percentile(err, 90)  # measured 0.017 mm


def test_encode_known_weights(crosstopo, facekit_dir):
    from nfrtool.exchange.weights import read_weights

    d, W, gt, tgt = crosstopo
    _run("encode", d / "src", "-o", d / "w.csv", "--facekit", facekit_dir)
    w, frames = read_weights(d / "w.csv")
    assert frames == [f"frame{j:03d}" for j in range(len(W))]
    mae = np.abs(w - W).mean()
    big = np.abs(w - W)[W > 0.3]
    print(f"encode: AU MAE {mae:.4f} (zeros {np.abs(W).mean():.4f}); active-weight MAE {big.mean():.4f}")
    assert mae < 0.0015, mae  # measured 0.00074 (answering zeros: 0.18)
    assert big.mean() < 0.0015, big.mean()  # measured 0.00072 on the 55 weights > 0.3


# --------------------------------------------------------------------------- realmotion


@pytest.fixture(scope="module")
def realmotion(arkit_face, arkit_csv, tmp_path_factory):
    """The ARKit face mesh driven by 4 Live Link frames through its artist targets; target: a
    re-proportioned copy on a new triangulation; reference: deformation transfer on the known correspondence."""
    m, targets = arkit_face
    d = tmp_path_factory.mktemp("realmotion")
    names = list(targets)
    D = np.stack([targets[n] for n in names])
    W = livelink_to_ict(arkit_csv, names)
    rng = np.random.default_rng(1)
    chunks = np.array_split(np.arange(len(W)), 4)
    ids = np.array([c[np.argmax(W[c].sum(1) + 1e-3 * rng.random(len(c)))] for c in chunks])
    v0, f0 = m.vertices, m.faces
    t0 = change_identity(v0)
    nf, tri, bary = resample(t0, f0, int(len(f0) * 0.75))
    write_mesh(d / "target.obj", vertices=carry(t0, f0, tri, bary), faces=nf)
    refs = []
    for i, fi in enumerate(ids):
        s1 = v0 + np.tensordot(W[fi], D, axes=1)
        write_mesh(d / "src" / f"f{i:03d}.obj", vertices=s1, faces=f0)
        refs.append(carry(deformation_transfer(v0, s1, t0, f0), f0, tri, bary))
    return d, carry(t0, f0, tri, bary), np.array(refs)


def _realmotion_scores(d: Path, t0: np.ndarray, refs: np.ndarray, out: str) -> tuple[np.ndarray, np.ndarray]:
    rel, cos = [], []
    for i, ref in enumerate(refs):
        o = read_mesh(d / out / f"f{i:03d}.obj").vertices
        dr, do = ref - t0, o - t0
        rel.append(np.linalg.norm(o - ref, axis=1).sum() / np.linalg.norm(dr, axis=1).sum())
        cos.append((dr * do).sum() / (np.linalg.norm(dr) * np.linalg.norm(do) + 1e-12))
    return np.array(rel), np.array(cos)


def test_retarget_realmotion_default_path(realmotion, facekit_dir):
    """No source neutral: the transfer back end estimates it from the frames (the weak spot)."""
    d, t0, refs = realmotion
    rep = _run("retarget", d / "src", d / "target.obj", "-o", d / "out", "--facekit", facekit_dir,
               "--json", d / "r.json")
    assert rep["method"] == "transfer" and rep["motion"] == "transfer"
    rel, cos = _realmotion_scores(d, t0, refs, "out")
    print(f"realmotion (estimated neutral): relative error {rel.mean():.3f} (worst {rel.max():.3f}), "
          f"cosine {cos.mean():.3f}")
    assert rel.mean() < REALMOTION_NO_NEUTRAL, rel  # see the measured figure beside the constant
    assert cos.mean() > 0.75, cos


def test_retarget_realmotion_with_source_neutral(realmotion, arkit_face, facekit_dir):
    """With the source's neutral the motion itself is transferred: near the reference."""
    d, t0, refs = realmotion
    m, _ = arkit_face
    write_mesh(d / "source_neutral.obj", vertices=m.vertices, faces=m.faces)
    rep = _run("retarget", d / "src", d / "target.obj", "-o", d / "out_sn", "--facekit", facekit_dir,
               "--source-neutral", d / "source_neutral.obj", "--json", d / "r_sn.json")
    assert rep["method"] == "transfer" and rep["motion"] == "transfer"
    rel, cos = _realmotion_scores(d, t0, refs, "out_sn")
    print(f"realmotion (given neutral): relative error {rel.mean():.3f} (worst {rel.max():.3f}), cosine {cos.mean():.3f}")
    assert rel.mean() < REALMOTION_WITH_NEUTRAL, rel
    assert rel.max() < 2 * REALMOTION_WITH_NEUTRAL, rel
    assert cos.mean() > 0.95, cos


# --------------------------------------------------------------------------- blendshapes


def _lip_rows(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Upper and lower lip vertices of a face mesh with a mouth opening: the boundary loop of the lower
    face nearest the symmetry plane, each vertex labelled by whether its triangles lie above or below it
    (the lips of a neutral touch, so their heights alone do not tell them apart)."""
    import scipy.sparse.csgraph as cg

    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    u, c = np.unique(e, axis=0, return_counts=True)
    b = u[c == 1]
    g = sp.coo_matrix((np.ones(len(b)), (b[:, 0], b[:, 1])), shape=(len(v), len(v)))
    _, lab = cg.connected_components(g, directed=False)
    loops = [np.unique(b[lab[b[:, 0]] == k]) for k in np.unique(lab[b[:, 0]])]
    centre = v.mean(0)
    mouth = min((lp for lp in loops if 8 <= len(lp) < len(v) // 10 and v[lp, 1].mean() < centre[1]),
                key=lambda lp: abs(v[lp, 0].mean() - centre[0]))
    # walk the loop, cut it at its two corners (extreme x) into two arcs; the upper lip is the arc
    # whose triangles lie higher
    nb = {i: [] for i in mouth}
    for x, y in b[np.isin(b[:, 0], mouth)]:
        nb[x].append(y)
        nb[y].append(x)
    order = [int(mouth[0])]
    while len(order) < len(mouth):
        nxt = [n for n in nb[order[-1]] if n not in order]
        if not nxt:
            break
        order.append(nxt[0])
    order = np.array(order)
    i0, i1 = sorted((int(np.argmin(v[order, 0])), int(np.argmax(v[order, 0]))))
    arcs = [order[i0 + 1:i1], np.concatenate([order[i1 + 1:], order[:i0]])]
    cen_y = v[f].mean(1)[:, 1]
    height = [cen_y[np.isin(f, a).any(axis=1)].mean() for a in arcs]
    return (arcs[0], arcs[1]) if height[0] > height[1] else (arcs[1], arcs[0])


def test_blendshapes_arkit_face_mesh(arkit_face, facekit_dir, tmp_path):
    m, targets = arkit_face
    _run("blendshapes", m.path, "-o", tmp_path / "bs", "--facekit", facekit_dir, "--no-glb")
    outs = {arkit_key(p.stem): p for p in (tmp_path / "bs").glob("*.obj")}
    neutral = read_mesh(outs["neutral"]).vertices
    np.testing.assert_allclose(neutral, m.vertices, atol=1e-6)
    scores = {}
    for name, g in targets.items():
        k = arkit_key(name)
        cands = [k] if k in outs else [k + "left", k + "right"] if k + "left" in outs else []
        if not cands or k == "tongueout":
            continue
        pd = sum(read_mesh(outs[c]).vertices - m.vertices for c in cands)
        scores[name] = np.linalg.norm(pd - g, axis=1).sum() / np.linalg.norm(g, axis=1).sum()
    vals = np.array(list(scores.values()))
    print(f"blendshapes: median {np.median(vals):.3f}, mean {vals.mean():.3f}, "
          f"{(vals < 1).sum()}/{len(vals)} better than nothing")
    assert len(scores) == 51
    # measured 0.697 with the packaged ARKit convention (learned from ICT, this head and the Rocketbox
    # head: a consensus, so worse here than ICT's own shapes one-to-one, 0.606; leave-one-out 0.836)
    assert np.median(vals) < 0.76, np.median(vals)
    assert (vals < 1).sum() >= 45, (vals < 1).sum()  # measured 51/51 better than doing nothing
    # jawOpen opens the mouth downwards: the lower lip moves, the upper lip (nearly) stays
    upper, lower = _lip_rows(m.vertices, m.faces)
    jaw = read_mesh(outs["jawopen"]).vertices - m.vertices
    up, low = np.linalg.norm(jaw[upper], axis=1).mean(), np.linalg.norm(jaw[lower], axis=1).mean()
    g_up, g_low = (np.linalg.norm(targets["jawOpen"][x], axis=1).mean() for x in (upper, lower))
    print(f"jawOpen: upper lip {up:.3f}, lower lip {low:.3f} (artist: {g_up:.3f}, {g_low:.3f})")
    assert g_low > 4 * g_up  # the split found the lips (artist: 32.5 vs 4.1 mm)
    assert low > 0.5 * g_low, (low, g_low)  # measured 30 mm (artist 32.5)
    assert low > 2.5 * up, (up, low)  # measured 30 vs 7 mm (ratio 4.3); lips swapped: 12 vs 15
    assert (jaw[lower, 1] < 0).mean() > 0.9  # the lower lip goes down


# --------------------------------------------------------------------------- rig / animate on an ICT head


@pytest.fixture(scope="module")
def ict_head(ict, tmp_path_factory):
    """ICT test identity 93's full head (eyeballs, teeth, lashes…) as the user would export it."""
    full, _ = ict
    d = tmp_path_factory.mktemp("icthead")
    wid = _one_hot(TEST_IDENTITIES[2])
    write_mesh(d / "head.obj", full.mesh(full.evaluate(wid)))
    return d, full, wid


def _region(name: str) -> slice:
    from nfrtool.faces.ict import REGIONS

    return slice(*REGIONS[name])


def test_rig_ict_head_against_rig(ict_head, facekit_dir):
    """``rig --weights``: two poses of ICT's own head against the rig's answer; a blink must leave the
    set-aside eyeballs where they are (ICT's blink moves the lids only: truth 0 mm)."""
    d, full, wid = ict_head
    names = list(full.names)
    W = np.zeros((2, 53))
    for n, x in (("jawOpen", 0.6), ("mouthSmile_L", 0.7), ("browInnerUp_R", 0.8)):
        W[0, names.index(n)] = x
    W[1, names.index("eyeBlink_L")] = W[1, names.index("eyeBlink_R")] = 1.0
    (d / "w.csv").write_text("frame," + ",".join(names) + "\n"
                             + "".join(f"{k}," + ",".join(map(str, w)) + "\n" for k, w in zip(("pose", "blink"), W)))
    _run("rig", d / "head.obj", "--weights", d / "w.csv", "-o", d / "posed", "--facekit", facekit_dir)
    rest = full.evaluate(wid)
    face = _region("face")
    out = read_mesh(d / "posed" / "pose.obj").vertices
    truth = full.evaluate(wid, W[0])
    err = 10 * np.linalg.norm(out[face] - truth[face], axis=1)
    moved = 10 * np.linalg.norm(truth[face] - rest[face], axis=1)
    print(f"rig: face error median {np.median(err):.4f} mm, mean {err.mean():.4f} (motion {moved.mean():.3f})")
    assert moved.mean() > 1.5  # measured 3.36 mm
    assert np.median(err) < 0.003, np.median(err)  # measured 0.0015 mm (the surface the rig fit sees)
    assert err.mean() < 0.5, err.mean()  # measured 0.250 mm (set-aside rims of the cut eyes/mouth dominate)
    blink = read_mesh(d / "posed" / "blink.obj").vertices
    lid = 10 * np.linalg.norm(blink[face] - rest[face], axis=1).max()
    assert lid > 5  # the lids did close (measured 9.6 mm)
    for eye in ("eyeball_left", "eyeball_right"):
        move = 10 * np.linalg.norm(blink[_region(eye)] - rest[_region(eye)], axis=1)
        print(f"blink: {eye} moved up to {move.max():.3f} mm")
        assert move.max() < 0.1, (eye, move.max())  # measured 0.000 mm (2.3 / 2.7 mm before frame.FollowParams)


def test_animate_ict_head_from_livelink(ict_head, facekit_dir, arkit_csv):
    d, full, wid = ict_head
    W = livelink_to_ict(arkit_csv, full.names)
    start, every, end = 300, 400, 1500
    _run("animate", d / "head.obj", "--arkit", arkit_csv, "--start", start, "--every", every, "--end", end,
         "-o", d / "anim", "--facekit", facekit_dir)
    outs = sorted((d / "anim").glob("*.obj"))
    idx = list(range(start, end, every))
    assert len(outs) == len(idx)
    face = _region("face")
    err, moved = [], []
    for p, i in zip(outs, idx):
        truth = full.evaluate(wid, W[i])
        out = read_mesh(p).vertices
        err.append(10 * np.linalg.norm(out[face] - truth[face], axis=1))
        moved.append(10 * np.linalg.norm(truth[face] - full.evaluate(wid)[face], axis=1).mean())
    print(f"animate: face error per frame {[round(e.mean(), 4) for e in err]} mm (motion {np.round(moved, 3)})")
    assert min(moved) > 0.5  # measured 1.06-2.71 mm
    assert max(np.median(e) for e in err) < 0.003, err  # measured 0.0006-0.0014 mm
    assert max(e.mean() for e in err) < 0.3, err  # measured 0.10-0.15 mm (set-aside rims dominate)
