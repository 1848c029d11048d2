"""Training data: the two synthetic ICT datasets of the NFR paper, and scan sequences.

ICT datasets (paper, Sec. "Datasets")
-------------------------------------
* **ICT-Random-AU**: ``n_random_ids`` random identities x ``n_random_aus`` random AU
  vectors per identity, split *by identity* (paper: 8 x 5,819, split 6/1/1; here the last
  ``max(1, round(n/8))`` identities are test, the ones before them validation).
  A random AU vector has 1..``max_active`` (default 8) active AUs with values U(0, 1); an
  active AU with a left/right partner switches the partner on too with probability 0.5
  (value = own value + N(0, 0.1), clipped to [0, 1]). Every identity gets its own AU draws.
* **ICT-Real-AU**: ``n_real_ids`` identities x ``n_real_frames`` ARKit frames (Live Link
  Face CSVs mapped to ICT's 53 names by :func:`nfrtool.aus.read_livelink`), frames picked
  evenly spaced over all given recordings, then split 8:1:1 *on frames* (random permutation).

Identities (held-out test identities)
-------------------------------------
ICT's identity files ``identityK.obj`` are its PCA modes (neutral + mode K, decreasing
magnitude). Train and validation identities are weight vectors with N(0, 1) entries on modes
0..89 and **exactly zero on modes 90..99**. Test identities are N(0, 1) on all 100 modes, so
every test identity has non-zero weights on modes 90..99, which no training or validation
sample ever uses: test identities are disjoint from the train/val identity space by
construction (and drawn from their own random stream). In ICT-Real-AU the train/val frames
are evaluated on ``n_real_ids`` train identities and the test frames on ``n_real_ids`` test
identities, so the sample count is still ``n_real_ids x n_real_frames``.

Storage is small: ``samples.npz`` holds the identity table (float64), per-sample identity
index, AU vectors (float32: the stored value *is* the sample's AU vector), split and
dataset labels and the frame provenance; ``template.npz`` the template topology; shapes are
evaluated on the fly from the rig by :class:`ICTDataset`, exactly (float64).

Scan sequences
--------------
:func:`load_scan_sequence` reads one subject's folder of same-topology frames;
:func:`read_multiface_tracked` reads Multiface's tracked meshes (layout below).
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nfrtool.core.errors import MeshError, NfrError, UsageError
from nfrtool.core.fs import save_npz, write_json
from nfrtool.core.paths import natural_key
from nfrtool.core.progress import info
from nfrtool.exchange.mesh import Mesh, read_mesh, write_mesh
from nfrtool.exchange.names import AU_NAMES, N_AU
from nfrtool.exchange.sequence import read_sequence, resolve_inputs
from nfrtool.exchange.weights import read_livelink
from nfrtool.faces.ict import N_IDENTITY, ICTRig, Template, load_rig, make_template

SPLITS = ("train", "val", "test")
DATASETS = ("random_au", "real_au")
#: Identity modes train/val identities may use; modes 90..99 are reserved for test identities.
TRAIN_ID_MODES = 90
#: Paper sizes (Sec. Datasets).
PAPER_SIZES = dict(n_random_ids=8, n_random_aus=5819, n_real_ids=22, n_real_frames=1630)
#: Quick defaults.
DEFAULT_SIZES = dict(n_random_ids=8, n_random_aus=64, n_real_ids=22, n_real_frames=40)
_FORMAT = 1


def _lr_partner() -> np.ndarray:
    """Index of each AU's left/right partner (-1 if none)."""
    idx = {n: i for i, n in enumerate(AU_NAMES)}
    out = np.full(N_AU, -1, np.int64)
    for n, i in idx.items():
        for a, b in (("_L", "_R"), ("_R", "_L")):
            if n.endswith(a) and n[:-2] + b in idx:
                out[i] = idx[n[:-2] + b]
    return out


def random_aus(rng: np.random.Generator, n: int, max_active: int = 8, pair_prob: float = 0.5) -> np.ndarray:
    """(n, 53) random AU vectors (see module docstring)."""
    partner = _lr_partner()
    out = np.zeros((n, N_AU))
    for i in range(n):
        k = int(rng.integers(1, max_active + 1))
        active = rng.choice(N_AU, size=k, replace=False)
        vals = rng.uniform(0.0, 1.0, size=k)
        out[i, active] = vals
        for a, v in zip(active, vals):
            p = partner[a]
            if p >= 0 and out[i, p] == 0 and rng.random() < pair_prob:
                out[i, p] = float(np.clip(v + rng.normal(0.0, 0.1), 0.0, 1.0))
    return out


def train_identities(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, 100) N(0,1) weights on modes 0..89, zero on 90..99."""
    w = np.zeros((n, N_IDENTITY))
    w[:, :TRAIN_ID_MODES] = rng.standard_normal((n, TRAIN_ID_MODES))
    return w


def test_identities(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, 100) N(0,1) weights on all modes (so non-zero on the held-out modes 90..99)."""
    return rng.standard_normal((n, N_IDENTITY))


def _split_counts(n: int) -> tuple[int, int, int]:
    """train/val/test counts for a by-identity split (8 -> 6/1/1)."""
    if n < 3:
        raise UsageError(f"need at least 3 identities for a train/val/test split, got {n}")
    k = max(1, round(n / 8))
    return n - 2 * k, k, k


def _frame_split(n: int) -> tuple[int, int, int]:
    """8:1:1 frame counts (at least one val and one test frame)."""
    if n < 3:
        raise UsageError(f"need at least 3 frames for a train/val/test split, got {n}")
    k = max(1, int(round(n * 0.1)))
    return n - 2 * k, k, k


def build_dataset(facekit: str | Path, out_dir: str | Path, arkit_csvs=(), template: str = "low",
                  n_random_ids: int = DEFAULT_SIZES["n_random_ids"], n_random_aus: int = DEFAULT_SIZES["n_random_aus"],
                  n_real_ids: int = DEFAULT_SIZES["n_real_ids"], n_real_frames: int = DEFAULT_SIZES["n_real_frames"],
                  seed: int = 0, max_active: int = 8, cache_dir=None, rig: ICTRig | None = None) -> dict:
    """Build ICT-Random-AU and ICT-Real-AU into ``out_dir``; returns the manifest.

    Writes ``manifest.json``, ``samples.npz`` and ``template.npz``. Set ``n_random_ids`` or
    ``n_real_ids`` to 0 to skip a dataset (Real-AU is skipped too when no CSV is given).
    ``rig``: an already loaded full rig (else loaded from ``facekit``).
    """
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise UsageError(f"{out}: exists and is not a folder")
    arkit_csvs = [Path(p) for p in arkit_csvs]
    for p in arkit_csvs:
        if not p.is_file():
            raise NfrError("no such ARKit CSV file", p)
    if rig is None:
        rig = load_rig(facekit, cache_dir=cache_dir)
    tmpl = make_template(rig, template, cache_dir=cache_dir)

    root = np.random.SeedSequence(seed)
    s_rid, s_rau, s_tid, s_real = root.spawn(4)
    rng_train_id, rng_au = np.random.default_rng(s_rid), np.random.default_rng(s_rau)
    rng_test_id, rng_real = np.random.default_rng(s_tid), np.random.default_rng(s_real)
    table = _SampleTable()
    counts: dict[str, dict[str, int]] = {}
    # ---- ICT-Random-AU: split by identity
    if n_random_ids > 0 and n_random_aus > 0:
        counts["random_au"] = _random_au_samples(table, (rng_train_id, rng_test_id, rng_au), n_random_ids,
                                                 n_random_aus, max_active)
    # ---- ICT-Real-AU: split on frames
    sources = []
    if n_real_ids > 0 and n_real_frames > 0 and arkit_csvs:
        W, src, frm = _read_arkit_frames(arkit_csvs, sources)
        counts["real_au"] = _real_au_samples(table, (W, src, frm), (rng_train_id, rng_test_id, rng_real),
                                             n_real_ids, n_real_frames)
    if not table.cols["split"]:
        raise UsageError("empty dataset: give Random-AU sizes > 0 or ARKit CSVs for Real-AU")

    identity_table, split_codes = _save_samples(out, table)
    extra = {} if tmpl.face_uv is None else {"face_uv": tmpl.face_uv}
    save_npz(out / "template.npz", compressed=True, vertex_ids=tmpl.vertex_ids, faces=tmpl.faces, **extra)
    sizes = {"n_random_ids": n_random_ids, "n_random_aus": n_random_aus,
             "n_real_ids": n_real_ids, "n_real_frames": n_real_frames, "max_active": max_active}
    manifest = _dataset_manifest(tmpl, rig, facekit, seed, sizes, counts, identity_table, split_codes, sources)
    write_json(out / "manifest.json", manifest, indent=1)
    return manifest


class _SampleTable:
    """The dataset's columns while it is built: the identity table (weights, split, dataset of each
    identity) and one entry per sample (identity index, AUs, split, dataset, source CSV, frame)."""

    def __init__(self) -> None:
        self.id_table: list[np.ndarray] = []
        self.id_split: list[str] = []
        self.id_dataset: list[str] = []
        self.cols: dict[str, list] = {k: [] for k in ("identity_index", "aus", "split", "dataset", "source", "frame")}

    def add_ids(self, w: np.ndarray, split: str, ds: str) -> list[int]:
        """Append identities ``w`` (n, 100); returns their indices in the table."""
        start = len(self.id_table)
        self.id_table.extend(w)
        self.id_split.extend([split] * len(w))
        self.id_dataset.extend([ds] * len(w))
        return list(range(start, start + len(w)))

    def add_samples(self, k: int, aus: np.ndarray, split: str, ds: str, source: list, frame: list) -> None:
        """Append ``len(aus)`` samples of identity ``k``."""
        n = len(aus)
        self.cols["identity_index"] += [k] * n
        self.cols["aus"].append(aus)
        self.cols["split"] += [split] * n
        self.cols["dataset"] += [ds] * n
        self.cols["source"] += source
        self.cols["frame"] += frame


def _random_au_samples(table: _SampleTable, rngs, n_ids: int, n_aus: int, max_active: int) -> dict[str, int]:
    """ICT-Random-AU, split by identity: ``n_aus`` random AU vectors per identity; returns the counts
    per split. ``rngs`` = (train identities, test identities, AUs) generators."""
    rng_train_id, rng_test_id, rng_au = rngs
    ntr, nva, nte = _split_counts(n_ids)
    groups = [("train", table.add_ids(train_identities(rng_train_id, ntr), "train", "random_au")),
              ("val", table.add_ids(train_identities(rng_train_id, nva), "val", "random_au")),
              ("test", table.add_ids(test_identities(rng_test_id, nte), "test", "random_au"))]
    counts = {}
    for split, ids in groups:
        for k in ids:
            au = random_aus(rng_au, n_aus, max_active=max_active)
            table.add_samples(k, au, split, "random_au", [-1] * n_aus, [-1] * n_aus)
        counts[split] = len(ids) * n_aus
    return counts


def _read_arkit_frames(arkit_csvs: list[Path], sources: list[dict]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """All frames of the Live Link CSVs: (weights (N, 53), source CSV index (N,), frame in it (N,));
    appends each CSV's description to ``sources``."""
    all_w, all_src, all_frame = [], [], []
    for si, p in enumerate(arkit_csvs):
        w, _ = read_livelink(p)
        all_w.append(w)
        all_src.append(np.full(len(w), si))
        all_frame.append(np.arange(len(w)))
        st = p.stat()
        sources.append({"path": str(p.resolve()), "name": p.name, "size": st.st_size, "frames": len(w)})
    return np.concatenate(all_w), np.concatenate(all_src), np.concatenate(all_frame)


def _real_au_samples(table: _SampleTable, frames, rngs, n_ids: int, n_frames: int) -> dict[str, int]:
    """ICT-Real-AU, split 8:1:1 on ``n_frames`` evenly picked frames; ``frames`` = (W, src, frm) from
    :func:`_read_arkit_frames`, ``rngs`` = (train identities, test identities, frame split). Returns
    the counts per split."""
    W, src, frm = frames
    rng_train_id, rng_test_id, rng_real = rngs
    if n_frames > len(W):
        raise UsageError(f"real frames {n_frames}: the ARKit CSVs hold only {len(W)} frames")
    pick = np.unique(np.linspace(0, len(W) - 1, n_frames).round().astype(np.int64))
    perm = rng_real.permutation(len(pick))
    ntr, nva, nte = _frame_split(len(pick))
    frame_groups = {"train": pick[perm[:ntr]], "val": pick[perm[ntr:ntr + nva]], "test": pick[perm[ntr + nva:]]}
    tr_ids = table.add_ids(train_identities(rng_train_id, n_ids), "train", "real_au")
    te_ids = table.add_ids(test_identities(rng_test_id, n_ids), "test", "real_au")
    counts = {}
    for split in SPLITS:
        fr = np.sort(frame_groups[split])
        ids = te_ids if split == "test" else tr_ids
        for k in ids:
            table.add_samples(k, W[fr], split, "real_au", src[fr].tolist(), frm[fr].tolist())
        counts[split] = len(ids) * len(fr)
    return counts


def _save_samples(out: Path, table: _SampleTable) -> tuple[np.ndarray, np.ndarray]:
    """Write ``samples.npz`` (making ``out``); returns (identity table (n, 100), split code per sample)."""
    cols = table.cols
    identity_table = np.array(table.id_table).reshape(-1, N_IDENTITY)
    aus = np.concatenate(cols["aus"]).astype(np.float32)
    split_codes = np.array([SPLITS.index(s) for s in cols["split"]], np.int8)
    ds_codes = np.array([DATASETS.index(d) for d in cols["dataset"]], np.int8)
    out.mkdir(parents=True, exist_ok=True)
    save_npz(out / "samples.npz", compressed=True, identities=identity_table,
                  identity_split=np.array([SPLITS.index(s) for s in table.id_split], np.int8),
                  identity_dataset=np.array([DATASETS.index(d) for d in table.id_dataset], np.int8),
                  identity_index=np.array(cols["identity_index"], np.int32), aus=aus,
                  split=split_codes, dataset=ds_codes,
                  source=np.array(cols["source"], np.int16), frame=np.array(cols["frame"], np.int32))
    return identity_table, split_codes


def _dataset_manifest(tmpl: Template, rig: ICTRig, facekit, seed: int, sizes: dict, counts: dict,
                      identity_table: np.ndarray, split_codes: np.ndarray, sources: list[dict]) -> dict:
    """The dataset's ``manifest.json`` content."""
    facekit_model = rig.source
    max_active = sizes["max_active"]
    return {
        "format": _FORMAT,
        "kind": "nfrtool-ict-dataset",
        "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
        "seed": int(seed),
        "template": {"name": tmpl.name, "vertices": tmpl.n_vertices, "faces": tmpl.n_faces},
        "facekit": {"path": str(facekit_model) if facekit_model else str(facekit), "rig_key": rig.key},
        "sizes": sizes,
        "counts": {**counts, "total": int(len(split_codes)),
                   "by_split": {s: int(np.sum(split_codes == i)) for i, s in enumerate(SPLITS)}},
        "identities": {"n": int(len(identity_table)), "train_val_modes": [0, TRAIN_ID_MODES - 1],
                       "test_modes": [0, N_IDENTITY - 1],
                       "scheme": "train/val: N(0,1) on identity modes 0-89, zero on 90-99; "
                                 "test: N(0,1) on all 100 modes (held-out modes 90-99 non-zero)"},
        "random_au": {"max_active": max_active, "pair_prob": 0.5, "values": "U(0,1)",
                      "split": "by identity"},
        "real_au": {"split": "8:1:1 on frames", "frame_pick": "evenly spaced over all CSVs",
                    "test_frames_use": "test identities"},
        "sources": sources,
        "files": {"samples": "samples.npz", "template": "template.npz"},
    }


# --------------------------------------------------------------------------- the dataset

class ICTDataset:
    """A dataset folder from :func:`build_dataset`, evaluated on the fly from the rig.

    ``ds[i]`` -> dict(neutral (V,3) float64 identity-only shape, expression (V,3) float64,
    aus (53,), identity (100,), split, dataset, index). ``len(ds)``, ``ds.split('train')``,
    ``ds.subset(dataset='real_au')``, ``ds.batch(indices)``, ``ds.export_obj(i, path)``.
    Needs no torch; wrap it in ``torch.utils.data.Dataset`` where needed.
    """

    def __init__(self, folder: str | Path, facekit: str | Path | None = None, rig: ICTRig | None = None,
                 cache_dir=None, _indices: np.ndarray | None = None, _shared: dict | None = None):
        self.folder = Path(folder)
        if _shared is None:
            mpath = self.folder / "manifest.json"
            if not mpath.is_file():
                raise NfrError("not an nfrtool dataset folder (no manifest.json)", self.folder)
            try:
                manifest = json.loads(mpath.read_text())
                z = np.load(self.folder / "samples.npz")
                samples = {k: z[k] for k in z.files}
                t = np.load(self.folder / "template.npz")
                tmpl = Template(manifest["template"]["name"], t["vertex_ids"].astype(np.int64),
                                t["faces"].astype(np.int64),
                                t["face_uv"].astype(np.int64) if "face_uv" in t.files else None)
            except (OSError, ValueError, KeyError) as exc:
                raise NfrError(f"broken dataset folder ({exc})", self.folder) from None
            if rig is None:
                fk = facekit if facekit is not None else manifest["facekit"]["path"]
                rig = load_rig(fk, cache_dir=cache_dir)
            if rig.vertex_ids is None:
                if manifest["facekit"].get("rig_key") and rig.key and rig.key != manifest["facekit"]["rig_key"]:
                    info(f"warning: {self.folder}: built from different ICT FaceKit files than {rig.source}")
                rig = rig.restrict(tmpl)
            elif not np.array_equal(rig.vertex_ids, tmpl.vertex_ids):
                raise UsageError("the given rig is restricted to another template than the dataset's")
            _shared = {"manifest": manifest, "samples": samples, "template": tmpl, "rig": rig}
        self._shared = _shared
        self.manifest: dict = _shared["manifest"]
        self.template: Template = _shared["template"]
        self.rig: ICTRig = _shared["rig"]
        s = _shared["samples"]
        self.indices = np.arange(len(s["split"])) if _indices is None else np.asarray(_indices, np.int64)

    # ---- views
    def __len__(self) -> int:
        return int(len(self.indices))

    @property
    def faces(self) -> np.ndarray:
        return self.template.faces

    def _view(self, mask: np.ndarray) -> ICTDataset:
        return ICTDataset(self.folder, _indices=self.indices[mask], _shared=self._shared)

    def split(self, name: str) -> ICTDataset:
        """Samples of one split ('train', 'val', 'test')."""
        if name not in SPLITS:
            raise UsageError(f"unknown split {name!r} (use {', '.join(SPLITS)})")
        return self._view(self._shared["samples"]["split"][self.indices] == SPLITS.index(name))

    def subset(self, dataset: str) -> ICTDataset:
        """Samples of one dataset ('random_au', 'real_au')."""
        if dataset not in DATASETS:
            raise UsageError(f"unknown dataset {dataset!r} (use {', '.join(DATASETS)})")
        return self._view(self._shared["samples"]["dataset"][self.indices] == DATASETS.index(dataset))

    # ---- samples
    def _global(self, i) -> np.ndarray:
        idx = np.asarray(i)
        n = len(self.indices)
        if np.any(idx < -n) or np.any(idx >= n):
            raise IndexError(f"sample index {i} out of range (dataset has {n})")
        return self.indices[idx]

    def identity_weights(self, i) -> np.ndarray:
        s = self._shared["samples"]
        return s["identities"][s["identity_index"][self._global(i)]]

    def au_weights(self, i) -> np.ndarray:
        return self._shared["samples"]["aus"][self._global(i)].astype(np.float64)

    def __getitem__(self, i: int) -> dict:
        if not isinstance(i, (int, np.integer)):
            raise TypeError("ICTDataset index must be an int (use batch() for several)")
        g = int(self._global(i))
        s = self._shared["samples"]
        wi = self.identity_weights(i)
        we = self.au_weights(i)
        neutral = self.rig.evaluate(wi)
        # (neutral + id) + expr: the same additions, in the same order, as rig.evaluate(wi, we)
        expression = neutral + (we @ self.rig.expression.reshape(N_AU, -1)).reshape(neutral.shape)
        return {"neutral": neutral, "expression": expression, "aus": we, "identity": wi,
                "split": SPLITS[int(s["split"][g])], "dataset": DATASETS[int(s["dataset"][g])], "index": g}

    def batch(self, indices) -> dict:
        """Vectorised samples: neutral/expression (B, V, 3), aus (B, 53), identity (B, 100)."""
        idx = np.asarray(indices, np.int64).reshape(-1)
        wi = self.identity_weights(idx)
        we = self.au_weights(idx)
        neutral = self.rig.evaluate(wi)
        # (neutral + id) + expr: the same additions, in the same order, as rig.evaluate(wi, we)
        expression = neutral + (we @ self.rig.expression.reshape(N_AU, -1)).reshape(neutral.shape)
        return {"neutral": neutral, "expression": expression, "aus": we, "identity": wi}

    def mesh(self, i: int, which: str = "expression") -> Mesh:
        if which not in ("expression", "neutral"):
            raise UsageError(f"which must be 'expression' or 'neutral', got {which!r}")
        return self.rig.mesh(self[i][which])

    def export_obj(self, i: int, path: str | Path, which: str = "expression") -> Path:
        """Write sample ``i`` (its expression, or its identity-only ``neutral``) as OBJ/PLY."""
        return write_mesh(path, self.mesh(i, which))


# --------------------------------------------------------------------------- scan sequences

def load_scan_sequence(folder: str | Path, neutral_frame: int | str | None = None,
                       progress: bool = False) -> tuple[Mesh, np.ndarray]:
    """One subject's sequence: (neutral Mesh, frames (N, V, 3) float64).

    ``folder`` holds mesh files of one topology (natural order). The neutral is
    ``neutral.<ext>`` in that folder (then not counted among the frames), or frame
    ``neutral_frame`` (an index into the frames, or a file name) when given.
    Raises :class:`MeshError` naming the first frame whose topology differs.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise NfrError("not a folder (expected one folder of mesh frames per subject)", folder)
    files = resolve_inputs([str(folder)])
    neutral_files = [p for p in files if p.stem.lower() == "neutral"]
    frames = [p for p in files if p not in neutral_files]
    if neutral_frame is None:
        if not neutral_files:
            raise NfrError("no neutral.obj (or other neutral.<ext>) in the folder; pass neutral_frame", folder)
        if not frames:
            raise NfrError("only a neutral mesh, no frames", folder)
        first, arr = read_sequence([neutral_files[0]] + frames, progress=progress)
        return first, arr[1:]
    frames = files if not neutral_files else frames
    if isinstance(neutral_frame, str) and not neutral_frame.lstrip("-").isdigit():
        names = [p.name for p in frames]
        if neutral_frame not in names:
            raise UsageError(f"neutral_frame {neutral_frame!r} is not a frame in {folder}")
        k = names.index(neutral_frame)
    else:
        k = int(neutral_frame)
        if not -len(frames) <= k < len(frames):
            raise UsageError(f"neutral_frame {k} out of range ({len(frames)} frames in {folder})")
    first, arr = read_sequence(frames, progress=progress)
    return first.with_vertices(arr[k]), arr


@dataclass
class MultifaceSequence:
    """Tracked meshes of one Multiface subject."""

    neutral: Mesh
    frames: np.ndarray               # (N, V, 3) float64, the tracked mesh's (head-pose-free) space, mm
    labels: list[tuple[str, str]]    # (expression folder, frame id) per frame
    transforms: np.ndarray | None    # (N, 3, 4) head pose (mesh -> world: R v + t), or None


def read_multiface_tracked(folder: str | Path, expressions: list[str] | None = None, stride: int = 1,
                           max_frames: int | None = None, neutral_expression: str = "E001_Neutral_Eyes_Open",
                           progress: bool = False) -> MultifaceSequence:
    """Read Multiface tracked meshes of one subject.

    Layout (facebookresearch/multiface ``documentation/DATA_STRUCTURE.md``)::

        m--<date>--<id>--GHS/tracked_mesh/<EXPRESSION>/<frame>.obj   (+ <frame>.bin, <frame>_transform.txt)

    ``folder`` may be the subject root or its ``tracked_mesh/``. Vertices come from the
    ``.bin`` files (float32 x V x 3, the OBJ's vertex order) where present, else the OBJs;
    the topology from the first OBJ. The tracked meshes are in the head's own frame already
    (``<frame>_transform.txt`` is the 3x4 head pose mapping them to world, kept in
    ``transforms``). The neutral is the first frame of ``neutral_expression`` when present,
    else the first frame. Units: millimetres.
    """
    root = Path(folder)
    tm = root / "tracked_mesh" if (root / "tracked_mesh").is_dir() else root
    if not tm.is_dir():
        raise NfrError("no tracked_mesh/ folder (expected a Multiface subject folder)", root)
    exp_dirs = sorted((d for d in tm.iterdir() if d.is_dir()), key=lambda d: natural_key(d.name))
    if expressions is not None:
        want = set(expressions)
        exp_dirs = [d for d in exp_dirs if d.name in want]
    items: list[tuple[str, Path]] = []
    for d in exp_dirs:
        objs = sorted((p for p in d.iterdir() if p.suffix.lower() == ".obj"), key=lambda p: natural_key(p.name))
        items += [(d.name, p) for p in objs[::max(1, stride)]]
    if max_frames is not None:
        items = items[:max_frames]
    if not items:
        raise NfrError("no tracked meshes (<EXPRESSION>/<frame>.obj) found", tm)
    topo = read_mesh(items[0][1])
    V = topo.n_vertices
    frames = np.empty((len(items), V, 3))
    transforms = np.full((len(items), 3, 4), np.nan)
    from nfrtool.core.progress import progress_bar

    for i, (_, p) in enumerate(progress_bar(items, desc="reading Multiface", disable=not progress)):
        b = p.with_suffix(".bin")
        if b.is_file():
            v = np.fromfile(b, dtype=np.float32).astype(np.float64)
            if v.size != 3 * V:
                raise MeshError(f"{v.size // 3} vertices, the first frame {items[0][1].name} has {V}", b)
            frames[i] = v.reshape(V, 3)
        else:
            m = read_mesh(p) if i else topo
            if m.n_vertices != V or (i and not np.array_equal(m.faces, topo.faces)):
                raise MeshError(f"topology differs from the first frame {items[0][1].name}", p)
            frames[i] = m.vertices
        tp = p.with_name(p.stem + "_transform.txt")
        if tp.is_file():
            try:
                transforms[i] = np.loadtxt(tp).reshape(-1)[:12].reshape(3, 4)
            except ValueError:
                raise NfrError("not a 3x4 head-pose matrix", tp) from None
    labels = [(e, p.stem) for e, p in items]
    k = next((i for i, (e, _) in enumerate(labels) if e == neutral_expression), 0)
    has_t = bool(np.all(np.isfinite(transforms)))
    return MultifaceSequence(topo.with_vertices(frames[k]), frames, labels, transforms if has_t else None)
