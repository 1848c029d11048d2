"""ARKit conventions learned from several artist rigs, scored leave-one-out on every dev head.

    python benchmarks/conventions.py [--facekit DIR] [--json OUT.json] [--write-asset]

The dev rigs (``../shared/data/wild``): the ARKit face mesh (51 targets), a Rocketbox game avatar
(Z-up, 52) and a stylised sloth (50). Each is standardized (sealed lips split) and fitted through the
same calls as ``nfrtool blendshapes`` (:class:`~nfrtool.backends.common.RigTarget`, its landmarks); for each
head the convention (:func:`nfrtool.rigfit.convention.learn_convention`) is learned from ICT and the
*other* heads, and that head's shapes are made with it exactly as ``nfrtool blendshapes`` makes them
(carried, lip stretch relaxed, noise floor, back into the user's frame). Printed per head: median
relative error (sum_v |ours - artist| / sum_v |artist|, the measure of
``../shared/tools/check_blendshapes.py``), shapes better than doing nothing, and the median with each
shape at its best gain, for ICT's shapes one-to-one and for the leave-one-out convention.

``--write-asset`` learns the packaged convention (``nfrtool/assets/conventions/``) from the rigs whose
licences allow redistributing a model made from them (ICT: MIT, ARKit face mesh: Apache-2.0,
Rocketbox: MIT; not the sloth: Unity Companion Licence, internal testing only).
"""
from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nfrtool.backends.common import RigTarget
from nfrtool.exchange.mesh import read_mesh, read_target_deltas
from nfrtool.exchange.names import shapes_for_names
from nfrtool.faces.facekit import FaceKit
from nfrtool.rigfit.convention import ASSET, Convention, ConventionParams, RigExample, learn_convention
from nfrtool.standardize.frame import prepare

WILD = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "wild"
#: name, neutral, targets, given axes, whether a model learned from it may be redistributed
RIGS = (("arkit", "arkit_reference_neutral.obj", "arkit_reference_blendshapes.zip", {}, True),
        ("rocketbox", "rigged/rocketbox_f002_head_neutral.obj", "rigged/rocketbox_f002_head_blendshapes.npz", {},
         True),
        ("sloth", "rigged/unity_sloth_neutral.obj", "rigged/unity_sloth_blendshapes.npz", {}, False))


@dataclass
class Head:
    """One dev head: its canonical frame, fit, artist deltas (user frame and canonical)."""

    name: str
    tp: object
    fit: object
    user: dict
    redistributable: bool

    def example(self) -> RigExample:
        c = {k: self.tp.to_canonical(self.tp.user.vertices + _on_split(self.tp, d)) - self.tp.vertices
             for k, d in self.user.items()}
        return RigExample(self.fit, c, self.name)


def _on_split(tp, d: np.ndarray) -> np.ndarray:
    """Artist deltas (V, 3) of the input's vertices carried onto the head as rigged (its sealed lips split:
    each copy moves as the vertex it copies)."""
    dup = (tp.report.get("lips_split") or {}).get("duplicated_vertices")
    return d if not dup else np.concatenate([d, d[np.asarray(dup, np.int64)]])


def load_heads(fk: FaceKit, rig) -> list[Head]:
    heads = []
    for name, neu, tgt, axes, ok in RIGS:
        mesh = read_mesh(WILD / neu)
        tp = prepare(mesh, True, "auto", fk, split_lips=True, **axes)  # as the CLI prepares a head to rig
        fit = RigTarget(rig, tp.vertices, tp.faces, convention=None, landmarks=tp.landmarks()).fit
        user = {k: v for k, v in read_target_deltas(WILD / tgt, mesh.vertices).items()
                if k.lower() != "tongueout" and not k.lower().startswith("viseme")}
        heads.append(Head(name, tp, fit, user, ok))
    return heads


def user_shapes(head: Head, rig, fields=None) -> dict:
    """{lower-case ARKit name: (V, 3) user-frame deltas} as ``nfrtool blendshapes --names arkit`` writes them."""
    tp = head.tp
    conv = None if fields is None else Convention(np.asarray(fields), np.ones(len(fields), bool))
    d = RigTarget(rig, tp.vertices, tp.faces, convention=conv, landmarks=tp.landmarks()).blendshapes()
    n = len(next(iter(head.user.values())))
    user = tp.shape_deltas(d)[:, :n]  # as exported (eyeLook* turn the eyeballs), the input's own vertices
    arr, names = shapes_for_names(user, "arkit", warn_tongue=False)
    return {n.lower(): a for n, a in zip(names, arr)}


def score(head: Head, ours: dict) -> dict:
    """Median relative error, shapes better than nothing, median at each shape's best gain."""
    err, best = [], []
    for k, g in head.user.items():
        o = ours.get(k.lower())
        den = float(np.linalg.norm(g, axis=1).sum())
        if o is None or den == 0:
            continue
        err.append(float(np.linalg.norm(o - g, axis=1).sum()) / den)
        best.append(min(float(np.linalg.norm(s * o - g, axis=1).sum()) / den for s in np.linspace(0, 3, 121)))
    e = np.array(err)
    return {"median": float(np.median(e)), "better": int((e < 1).sum()), "shapes": len(e),
            "best_gain_median": float(np.median(best)), "per_shape": dict(zip([k for k in head.user], err))}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--facekit", default=None)
    ap.add_argument("--json", default=None)
    ap.add_argument("--write-asset", action="store_true", help="learn and write the packaged convention")
    ap.add_argument("--smooth", type=float, default=ConventionParams.smooth)
    ap.add_argument("--ict-weight", type=float, default=ConventionParams.ict_weight)
    ap.add_argument("--still-weight", type=float, default=ConventionParams.still_weight,
                    help="doing nothing as this many more voters (ConventionParams.still_weight)")
    a = ap.parse_args(argv)
    fk = FaceKit.of(a.facekit)
    rig = fk.fit_rig()
    prm = ConventionParams(smooth=a.smooth, ict_weight=a.ict_weight, still_weight=a.still_weight)
    t0 = time.perf_counter()
    heads = load_heads(fk, rig)
    print(f"{len(heads)} heads standardized and fitted in {time.perf_counter() - t0:.0f} s")
    rows = {}
    for h in heads:
        t1 = time.perf_counter()
        conv = learn_convention([o.example() for o in heads if o is not h], rig, prm, progress=False)
        one, loo = score(h, user_shapes(h, rig)), score(h, user_shapes(h, rig, conv.fields))
        rows[h.name] = {"ict": one, "loo": loo, "learned_from": conv.sources, "seconds": time.perf_counter() - t1}
        print(f"{h.name:10s} ICT one-to-one: median {one['median']:.3f}, {one['better']}/{one['shapes']} better, "
              f"best-gain {one['best_gain_median']:.3f} | leave-one-out: median {loo['median']:.3f}, "
              f"{loo['better']}/{loo['shapes']} better, best-gain {loo['best_gain_median']:.3f} "
              f"({rows[h.name]['seconds']:.0f} s)", flush=True)
    if a.write_asset:
        conv = learn_convention([h.example() for h in heads if h.redistributable], rig, prm)
        conv.save(ASSET)
        ins = {h.name: score(h, user_shapes(h, rig, conv.fields)) for h in heads}
        for n, s in ins.items():
            print(f"packaged convention on {n}: median {s['median']:.3f}, {s['better']}/{s['shapes']} better "
                  f"({'in-sample' if n in conv.sources else 'held out'})")
        rows["packaged"] = {"sources": conv.sources, **{n: {k: v for k, v in s.items() if k != "per_shape"}
                                                        for n, s in ins.items()}}
        print(f"wrote {ASSET}")
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
