"""Renders per second at ~7k triangles, 256x256, RGB + depth (and the CNN feature stack).

    python benchmarks/render.py [--n 100] [--size 256]
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np


def face_like_grid(n: int = 60) -> tuple[np.ndarray, np.ndarray]:
    """Height field of n x n vertices, 2 (n-1)^2 triangles (6962 for n=60), face-sized (cm)."""
    g = np.linspace(-1.0, 1.0, n)
    X, Y = np.meshgrid(g * 8.0, g * 11.0)
    Z = 6.0 * np.sqrt(np.clip(1 - (X / 8) ** 2 - (Y / 11) ** 2, 0, 1)) + 3.0 * np.exp(-(X**2 + Y**2) / 3.0)
    i = (np.arange(n - 1)[:, None] * n + np.arange(n - 1)[None, :]).ravel()
    F = np.concatenate([np.stack([i, i + 1, i + n + 1], -1), np.stack([i, i + n + 1, i + n], -1)])
    return np.c_[X.ravel(), Y.ravel(), Z.ravel()], F


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--n", type=int, default=100, help="renders to time")
    ap.add_argument("--size", type=int, default=256)
    args = ap.parse_args()

    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a source tree
    from nfrtool.geometry.render import Renderer

    V, F = face_like_grid()
    t0 = time.perf_counter()
    r = Renderer(size=args.size)
    t_create = time.perf_counter() - t0
    t0 = time.perf_counter()
    r.render(V, F)
    t_first = time.perf_counter() - t0
    print(f"platform={r.platform} size={args.size} triangles={len(F)} vertices={len(V)}")
    print(f"renderer creation {t_create * 1e3:.0f} ms, first render {t_first * 1e3:.0f} ms")
    import OpenGL.GL as gl

    print("GL renderer:", gl.glGetString(gl.GL_RENDERER).decode())
    for name, fn in (("render (rgb+depth)", lambda: r.render(V, F)),
                     ("render_features (4ch)", lambda: r.render_features(V, F))):
        t0 = time.perf_counter()
        for _ in range(args.n):
            fn()
        dt = (time.perf_counter() - t0) / args.n
        print(f"{name:24s} {1 / dt:7.1f} renders/s  ({dt * 1e3:.1f} ms each)")
    r.close()


if __name__ == "__main__":
    main()
