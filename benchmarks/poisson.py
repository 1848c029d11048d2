"""Poisson solver: factorisation and per-frame solve time at ~3.7k, 10k and 40k vertices.

Run by hand: `python benchmarks/poisson.py`. Prints a Markdown table.
"""
from __future__ import annotations

import os
import platform
import time

import numpy as np

from nfrtool.geometry.operators import JacobianOperator
from nfrtool.geometry.poisson import PoissonSolver


def mesh_with(n_vertices: int):
    """A bumpy n x n height-field grid (cm) with about n_vertices vertices."""
    n = int(round(np.sqrt(n_vertices)))
    g = np.linspace(-10, 10, n)
    X, Y = np.meshgrid(g, g)
    v = np.column_stack([X.ravel(), Y.ravel(), 2 * np.sin(X.ravel() / 3) * np.cos(Y.ravel() / 4)])
    i, j = np.meshgrid(np.arange(n - 1), np.arange(n - 1))
    a = (j * n + i).ravel()
    f = np.concatenate([np.column_stack([a, a + 1, a + n + 1]), np.column_stack([a, a + n + 1, a + n])])
    return v, f.astype(np.int64)


def main(batch: int = 100) -> None:
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores; batch {batch} frames")
    print("| vertices | triangles | backend | factorise (ms) | solve/frame (ms) | jacobians/frame (ms) |")
    print("|---:|---:|---|---:|---:|---:|")
    rng = np.random.default_rng(0)
    for target in (3700, 10000, 40000):
        v, f = mesh_with(target)
        t = time.perf_counter()
        solver = PoissonSolver(v, f)
        t_fac = time.perf_counter() - t
        frames = v[None] * (1 + 0.05 * rng.standard_normal((batch, 1, 3)))
        op = JacobianOperator(v, f)
        t = time.perf_counter()
        J = op(frames)
        t_jac = (time.perf_counter() - t) / batch
        t = time.perf_counter()
        solver.solve(J)
        t_sol = (time.perf_counter() - t) / batch
        print(f"| {len(v)} | {len(f)} | {solver.backend} | {1e3 * t_fac:.1f} | {1e3 * t_sol:.2f} | {1e3 * t_jac:.2f} |")


if __name__ == "__main__":
    main()
