"""ICT neutral fits and blendshape deltas through the content-keyed cache."""
from __future__ import annotations

import numpy as np

from nfrtool.core.cache import cache_key, complete, from_doc, load, memo, rig_key, save, to_doc

__all__ = ['fit_neutral_cached', 'blendshape_deltas_cached']


def fit_neutral_cached(vertices: np.ndarray, faces: np.ndarray, rig, **options):
    """:func:`nfrtool.fit.fit_neutral` cached by (vertices, faces, rig, options)."""
    from nfrtool.rigfit.neutral import NeutralFit, fit_neutral

    v = np.ascontiguousarray(vertices, np.float64)
    f = np.ascontiguousarray(faces, np.int64)
    arrays, opts = [v, f], dict(options)
    if opts.get("landmarks") is not None:  # hashed as an array (NaN rows: none), not listed in the options
        arrays.append(np.nan_to_num(np.ascontiguousarray(opts.pop("landmarks"), np.float64), nan=1e30))
        opts["landmarks"] = True
    key = cache_key("neutral", arrays, {"rig": rig_key(rig), **opts}, modules=("nfrtool.rigfit", "nfrtool.geometry"))
    hit = load("neutral", key)
    if hit is not None and complete(NeutralFit, hit, "n_"):
        try:
            nf = from_doc(NeutralFit, hit, "n_")
            nf.scale = float(nf.scale)
            nf.residual = float(nf.residual)
            return nf
        except (TypeError, ValueError):
            pass
    nf = fit_neutral(v, f, rig, **options)
    save("neutral", key, to_doc(nf, "n_"))
    return nf


def blendshape_deltas_cached(fit, rig, vertices: np.ndarray, faces: np.ndarray, **options) -> np.ndarray:
    """:func:`nfrtool.fit.blendshape_deltas` (53, V, 3) cached by (fit, mesh, rig, options)."""
    from nfrtool.rigfit.blendshapes import blendshape_deltas

    v = np.ascontiguousarray(vertices, np.float64)
    f = np.ascontiguousarray(faces, np.int64)
    shapes = options.get("shapes")
    arrays = [v, f, np.asarray(fit.vertices), np.asarray(fit.triangle), np.asarray(fit.bary)]
    if shapes is not None:  # a learned convention's fields: hashed as an array, not listed in the options
        arrays.append(np.ascontiguousarray(shapes, np.float32))
    key = cache_key("deltas", arrays,
                    {"rig": rig_key(rig), **{k: (v_ if not isinstance(v_, np.ndarray) else v_.tolist())
                                              for k, v_ in options.items() if k != "shapes"},
                     "shapes": shapes is not None},
                    modules=("nfrtool.rigfit", "nfrtool.geometry"))
    doc = memo("deltas", key, lambda: {"deltas": blendshape_deltas(fit, rig, v, f, **options)})
    return np.asarray(doc["deltas"])
