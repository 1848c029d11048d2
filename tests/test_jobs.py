"""nfrtool.jobs: the file-level standardize / augment / render jobs behind the thin CLI."""
from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from nfrtool.exchange.mesh import Mesh, write_mesh

pytestmark = [pytest.mark.facekit, pytest.mark.gl]


def test_standardize_files_reports_and_sheet_shows_the_cut(facekit_dir, tmp_path):
    """Written and failed inputs are reported; the sheet's 'after' panel draws the cut rims in red."""
    from nfrtool.jobs.files import standardize_files
    from nfrtool.standardize.template import ict_template

    tpl = ict_template(facekit_dir)
    write_mesh(tmp_path / "head.obj", Mesh(tpl.vertices + tpl.offset, tpl.faces))
    (tmp_path / "bad.obj").write_bytes(b"\x00\x01garbage")
    res = standardize_files([tmp_path / "head.obj", tmp_path / "bad.obj"], tmp_path / "out", facekit=facekit_dir,
                            sheet=tmp_path / "sheet.png")
    assert [w["input"] for w in res["written"]] == [str(tmp_path / "head.obj")]
    assert len(res["failed"]) == 1 and "bad.obj" in res["failed"][0]["error"]
    assert (tmp_path / "out" / "head.obj").exists() and not (tmp_path / "out" / "bad.obj").exists()
    im = np.asarray(Image.open(tmp_path / "sheet.png").convert("RGB")).astype(int)
    h, w, _ = im.shape
    before, after = im[:, : w // 2], im[:, w // 2:]
    red = lambda a: ((a[..., 0] > 80) & (a[..., 0] > 2 * a[..., 1]) & (a[..., 0] > 2 * a[..., 2])).sum()  # noqa: E731
    assert red(after) > 100 and red(before) == 0, (red(before), red(after))  # measured 0 / 193 red pixels


def test_sheet_labels_name_the_folder_only_where_two_files_share_a_name():
    from pathlib import Path

    from nfrtool.jobs.files import _labels

    assert _labels([Path("a/f0.obj"), Path("a/f1.obj")]) == ["f0", "f1"]
    assert _labels([Path("out/frame003.obj"), Path("gt/frame003.obj")]) == ["out/frame003", "gt/frame003"]
