"""nfrtool.core.fs: every output is atomic, gets touch's permissions, and a killed run's temps are cleaned."""
from __future__ import annotations

import json
import os
import stat
import subprocess

import numpy as np
import pytest

from nfrtool.core import fs
from nfrtool.exchange.mesh import Mesh, write_mesh
from nfrtool.exchange.weights import write_weights


def _mode(p) -> int:
    return stat.S_IMODE(os.stat(p).st_mode)


@pytest.fixture
def touch_mode(tmp_path) -> int:
    ref = tmp_path / "touched"
    subprocess.run(["touch", str(ref)], check=True)
    return _mode(ref)


def test_csv_json_mesh_get_touch_permissions(tmp_path, touch_mode):
    write_weights(tmp_path / "w.csv", np.zeros((2, 53)))
    fs.write_json(tmp_path / "report.json", {"a": np.float32(1.5), "b": np.arange(3)})
    write_mesh(tmp_path / "m.obj", Mesh(np.eye(3), np.array([[0, 1, 2]])))
    for name in ("w.csv", "report.json", "m.obj"):
        assert _mode(tmp_path / name) == touch_mode, name
    assert json.loads((tmp_path / "report.json").read_text()) == {"a": 1.5, "b": [0, 1, 2]}


def test_atomic_path_leaves_nothing_on_failure(tmp_path):
    dest = tmp_path / "out.txt"
    with pytest.raises(RuntimeError):
        with fs.atomic_path(dest) as tmp:
            tmp.write_text("half")
            raise RuntimeError("killed")
    assert list(tmp_path.iterdir()) == []


def test_atomic_dir_and_npz_round_trip(tmp_path):
    with fs.atomic_dir(tmp_path / "entry") as d:
        np.save(d / "x.npy", np.arange(4))
    assert np.array_equal(np.load(tmp_path / "entry" / "x.npy"), np.arange(4))
    fs.save_npz(tmp_path / "a.npz", compressed=True, y=np.ones(3))
    assert np.array_equal(np.load(tmp_path / "a.npz")["y"], np.ones(3))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.npz", "entry"]


def test_remove_stale_temps_only_removes_matching(tmp_path):
    out = tmp_path / "frame.obj"
    stale = tmp_path / ".frame.abcd1234.tmp.obj"
    other = tmp_path / ".other.abcd1234.tmp.obj"
    stale.write_text("x")
    other.write_text("x")
    assert fs.remove_stale_temps([out]) == 1
    assert not stale.exists() and other.exists()


def test_json_default_rejects_unknown_objects():
    with pytest.raises(TypeError):
        fs.to_json({"x": object()})
