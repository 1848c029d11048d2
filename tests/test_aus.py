"""AU names, ARKit mapping, CSV/JSON/Live Link IO."""
from __future__ import annotations

import json

import numpy as np
import pytest

from nfrtool.core.errors import NfrError, UsageError
from nfrtool.exchange.names import ARKIT_NAMES, AU_INDEX, AU_NAMES, arkit_to_ict, arkit_to_ict_names, ict_to_arkit
from nfrtool.exchange.weights import parse_assignments, read_livelink, read_weights, write_livelink, write_weights


def test_names_match_ict_json(facekit_dir):
    doc = json.loads((facekit_dir / "FaceXModel" / "vertex_indices.json").read_text())
    assert tuple(doc["expressions"]) == AU_NAMES


def test_mapping_52_to_53():
    assert len(AU_NAMES) == 53 and len(ARKIT_NAMES) == 52
    w = np.zeros((1, 52))
    w[0, ARKIT_NAMES.index("BrowInnerUp")] = 0.7
    w[0, ARKIT_NAMES.index("CheekPuff")] = 0.3
    w[0, ARKIT_NAMES.index("EyeBlinkLeft")] = 0.9
    w[0, ARKIT_NAMES.index("JawLeft")] = 0.2
    w[0, ARKIT_NAMES.index("MouthLeft")] = 0.4
    w[0, ARKIT_NAMES.index("TongueOut")] = 1.0
    ict = arkit_to_ict(w)[0]
    assert ict[AU_INDEX["browInnerUp_L"]] == ict[AU_INDEX["browInnerUp_R"]] == 0.7
    assert ict[AU_INDEX["cheekPuff_L"]] == ict[AU_INDEX["cheekPuff_R"]] == 0.3
    assert ict[AU_INDEX["eyeBlink_L"]] == 0.9 and ict[AU_INDEX["jawLeft"]] == 0.2
    assert ict[AU_INDEX["mouthLeft"]] == 0.4
    assert ict.sum() == pytest.approx(0.7 * 2 + 0.3 * 2 + 0.9 + 0.2 + 0.4)
    back = ict_to_arkit(ict[None])[0]
    expect = w[0].copy()
    expect[ARKIT_NAMES.index("TongueOut")] = 0
    np.testing.assert_allclose(back, expect)
    # every ICT name is fed by exactly one ARKit name
    fed = arkit_to_ict(np.eye(52))
    assert np.all(fed.sum(axis=0) == 1)


def test_pairs_averaged_on_export():
    ict = np.zeros((1, 53))
    ict[0, AU_INDEX["browInnerUp_L"]] = 0.2
    ict[0, AU_INDEX["browInnerUp_R"]] = 0.6
    assert ict_to_arkit(ict)[0, ARKIT_NAMES.index("BrowInnerUp")] == pytest.approx(0.4)


@pytest.mark.parametrize("suffix", [".csv", ".json"])
def test_weights_roundtrip(tmp_path, suffix):
    w = np.random.default_rng(0).uniform(0, 1, (5, 53))
    write_weights(tmp_path / f"w{suffix}", w, frames=[f"f{i}" for i in range(5)])
    back, frames = read_weights(tmp_path / f"w{suffix}")
    np.testing.assert_allclose(back, w, atol=1e-6)
    assert frames == [f"f{i}" for i in range(5)]


def test_livelink_real_file(arkit_csv, tmp_path):
    w, tc = read_livelink(arkit_csv)
    assert w.shape == (4030, 53) and len(tc) == 4030
    assert 0 <= w.min() and w.max() <= 1.01  # real recordings overshoot 1 slightly
    assert w[:, AU_INDEX["jawOpen"]].max() > 0.3  # a range-of-motion take opens the jaw
    write_livelink(tmp_path / "ll.csv", w[:50], frames=tc[:50])
    back, tc2 = read_weights(tmp_path / "ll.csv")  # auto-detected as Live Link
    np.testing.assert_allclose(back, w[:50], atol=1e-8)
    assert tc2 == tc[:50]


def test_livelink_header_case_insensitive(tmp_path):
    names = [n.lower() for n in ARKIT_NAMES]
    rows = ["timecode,blendshapecount," + ",".join(names), "00:00:00:00.000,52," + ",".join(["0.5"] * 52)]
    (tmp_path / "x.csv").write_text("\n".join(rows) + "\n")
    w, _ = read_livelink(tmp_path / "x.csv")
    assert w.shape == (1, 53) and np.all(w == 0.5)


def test_parse_assignments():
    w = parse_assignments(["jawOpen=0.8", "MouthSmileLeft=0.5", "browinnerup=0.25"])
    assert w[AU_INDEX["jawOpen"]] == 0.8 and w[AU_INDEX["mouthSmile_L"]] == 0.5
    assert w[AU_INDEX["browInnerUp_L"]] == w[AU_INDEX["browInnerUp_R"]] == 0.25
    with pytest.raises(UsageError):
        parse_assignments(["nope=1"])
    with pytest.raises(UsageError):
        parse_assignments(["jawOpen"])


def test_bad_weights_file(tmp_path):
    (tmp_path / "bad.csv").write_text("frame,jawOpen\n0,abc\n")
    with pytest.raises(NfrError, match="bad.csv.*line 2"):
        read_weights(tmp_path / "bad.csv")


def test_set_suggestions_and_tongue_out(capsys):
    import pytest

    from nfrtool.core.errors import UsageError
    from nfrtool.exchange.names import AU_INDEX
    from nfrtool.exchange.weights import parse_assignments

    with pytest.raises(UsageError, match="did you mean jawOpen"):
        parse_assignments(["jawOpn=1"])
    w = parse_assignments(["TongueOut=1", "jawOpen=0.5"])  # ARKit's TongueOut has no ICT shape
    assert w.sum() == 0.5 and w[AU_INDEX["jawOpen"]] == 0.5
    assert "tongue" in capsys.readouterr().err


def test_livelink_columns_by_header_shuffled_and_missing(tmp_path):
    """A take whose columns are reordered and partial: each shape gets its own column's value
    (matched by header, not position), missing shapes are 0, extra columns are ignored."""
    rng = np.random.default_rng(7)
    names = list(ARKIT_NAMES)
    rng.shuffle(names)
    keep = [n for n in names if n not in ("JawOpen", "EyeBlinkLeft", "MouthSmileRight", "CheekPuff")][:40]
    keep.insert(5, "JawOpen")
    keep.insert(17, "EyeBlinkLeft")
    vals = rng.uniform(0, 1, (3, len(keep))).round(4)
    header = ["HeadYaw", "Timecode", *keep[:20], "BlendShapeCount", *keep[20:], "LeftEyePitch"]
    lines = [",".join(header)]
    for i, row in enumerate(vals):
        cells = [f"{9.0 + i}", f"01:02:03:{i:02d}.000", *map(str, row[:20]), "52", *map(str, row[20:]), "0.25"]
        lines.append(",".join(cells))
    (tmp_path / "take.csv").write_text("\n".join(lines) + "\n")
    for w, tc in (read_livelink(tmp_path / "take.csv"), read_weights(tmp_path / "take.csv")):
        assert tc == [f"01:02:03:{i:02d}.000" for i in range(3)]
        col = {n: vals[:, k] for k, n in enumerate(keep)}
        np.testing.assert_array_equal(w[:, AU_INDEX["jawOpen"]], col["JawOpen"])
        np.testing.assert_array_equal(w[:, AU_INDEX["eyeBlink_L"]], col["EyeBlinkLeft"])
        assert not w[:, AU_INDEX["mouthSmile_R"]].any() and not w[:, AU_INDEX["cheekPuff_L"]].any()
        for n in keep:  # every named column lands on its ICT shape(s)
            for t in arkit_to_ict_names(n):
                np.testing.assert_array_equal(w[:, AU_INDEX[t]], col[n])
        missing = {t for n in ARKIT_NAMES if n not in keep for t in arkit_to_ict_names(n)}
        assert missing and not w[:, [AU_INDEX[t] for t in missing]].any()
