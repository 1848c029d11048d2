"""AU / ARKit weight files: nfrtool's CSV and JSON, Live Link Face CSV (read by header), timecodes."""
from __future__ import annotations

import csv
import io as _io
import json
from pathlib import Path

import numpy as np

from nfrtool.core.errors import NfrError, UsageError
from nfrtool.core.fs import write_json, write_text
from nfrtool.exchange.names import (
    ARKIT_NAMES,
    AU_INDEX,
    N_AU,
    arkit_to_ict,
    arkit_to_ict_names,
    ict_lookup,
    ict_to_arkit,
    shape_names,
    weights_for_names,
)

_LIVELINK_TAIL = ("HeadYaw", "HeadPitch", "HeadRoll", "LeftEyeYaw", "LeftEyePitch",
                  "LeftEyeRoll", "RightEyeYaw", "RightEyePitch", "RightEyeRoll")


def parse_assignments(items: list[str] | tuple[str, ...]) -> np.ndarray:
    """``["jawOpen=0.8", "mouthSmile_L=0.5"]`` -> (53,) weights. Names case-insensitive; ARKit names accepted."""
    w = np.zeros(N_AU)
    lookup = ict_lookup()
    for item in items:
        if "=" not in item:
            raise UsageError(f"weight assignment expects NAME=VALUE, got {item!r}")
        name, value = item.split("=", 1)
        try:
            val = float(value)
        except ValueError:
            raise UsageError(f"weight assignment {item!r}: {value!r} is not a number") from None
        targets = [lookup[name.strip().lower()]] if name.strip().lower() in lookup else arkit_to_ict_names(name.strip())
        if not targets and name.strip().lower() == "tongueout":
            from nfrtool.core.progress import warn

            warn("--set tongueOut: ICT FaceKit has no tongue shape; ignored")
            continue
        if not targets:
            import difflib

            close = difflib.get_close_matches(name.strip().lower(), list(lookup), n=1, cutoff=0.7)
            hint = f"; did you mean {lookup[close[0]]}?" if close else ""
            raise UsageError(f"weight assignment {item!r}: unknown blendshape {name!r} (see `nfrtool aus`){hint}")
        for t in targets:
            w[AU_INDEX[t]] = val
    return w


def write_weights(path: str | Path, weights: np.ndarray, frames: list[str] | None = None,
                  extra: np.ndarray | None = None, names: str = "ict") -> None:
    """Write (N, 53) weights as CSV (``frame`` + names [+ ext_0..]) or JSON (by suffix), atomically.

    ``names``: ``ict`` (53 columns) or ``arkit`` (52 lower-camel ARKit columns, pairs averaged,
    ``tongueOut`` 0); :func:`read_weights` reads either back.
    """
    path = Path(path)
    w = weights_for_names(weights, names)
    frames = [str(i) for i in range(len(w))] if frames is None else [str(f) for f in frames]
    name_set = names
    names = list(shape_names(name_set))
    cols = w
    if extra is not None:
        extra = np.atleast_2d(extra)
        names += [f"ext_{i}" for i in range(extra.shape[1])]
        cols = np.concatenate([w, extra], axis=1)
    if path.suffix.lower() == ".json":
        doc = {"names": names, "frames": [{"frame": f, "weights": dict(zip(names, map(float, row)))}
                                          for f, row in zip(frames, cols)]}
        write_json(path, doc, indent=1)
        return
    buf = _io.StringIO()
    wr = csv.writer(buf)
    wr.writerow(["frame", *names])
    for f, row in zip(frames, cols):
        wr.writerow([f, *(f"{x:.6f}" for x in row)])
    write_text(path, buf.getvalue())


def read_weights(path: str | Path) -> tuple[np.ndarray, list[str]]:
    """Read weights written by :func:`write_weights`, or a Live Link Face CSV (auto-detected).

    Returns ((N, 53) float64, frame labels). Columns not named are zero; names are matched
    case-insensitively; ARKit names are mapped (see module docstring).
    """
    path = Path(path)
    if not path.exists():
        raise NfrError("no such file", path)
    if path.suffix.lower() == ".json":
        return _read_weights_json(path)
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    if not rows or not rows[0]:
        raise NfrError("empty weights file", path)
    header = [h.strip() for h in rows[0]]
    lower = [h.lower() for h in header]
    if "timecode" in lower:
        return read_livelink(path)
    cols = _weights_csv_columns(lower)
    if not cols:
        raise NfrError("no blendshape columns found in header", path)
    fcol = lower.index("frame") if "frame" in lower else None
    return _weights_csv_rows(rows, cols, fcol, path)


def _json_frame_weights(weights: dict, lookup: dict) -> np.ndarray:
    """One JSON frame's ``{name: value}`` as (53,) ICT weights (ICT names, else ARKit names)."""
    w = np.zeros(N_AU)
    for k, v in weights.items():
        if k.lower() in lookup:
            w[AU_INDEX[lookup[k.lower()]]] = float(v)
        else:  # ARKit names (``names="arkit"``)
            for t in arkit_to_ict_names(k):
                w[AU_INDEX[t]] = float(v)
    return w


def _read_weights_json(path: Path) -> tuple[np.ndarray, list[str]]:
    """The JSON form of :func:`read_weights`."""
    try:
        doc = json.loads(path.read_text())
        lookup = ict_lookup()
        rows, frames = [], []
        for fr in doc["frames"]:
            rows.append(_json_frame_weights(fr["weights"], lookup))
            frames.append(str(fr.get("frame", len(frames))))
    except (ValueError, KeyError, TypeError) as exc:
        raise NfrError(f"not a weights JSON file ({exc})", path) from None
    return np.array(rows).reshape(-1, N_AU), frames


def _weights_csv_columns(lower: list[str]) -> dict[int, list[str]]:
    """CSV column index -> the ICT names it sets, from the lower-cased header (ICT or ARKit names)."""
    lookup = ict_lookup()
    cols = {}
    for j, h in enumerate(lower):
        if h in lookup:
            cols[j] = [lookup[h]]
        elif arkit_to_ict_names(h):
            cols[j] = arkit_to_ict_names(h)
    return cols


def _weights_csv_rows(rows: list[list[str]], cols: dict[int, list[str]], fcol: int | None,
                      path: Path) -> tuple[np.ndarray, list[str]]:
    """The data rows of a weights CSV (blank rows skipped): ((N, 53) weights, frame labels)."""
    out, frames = [], []
    for i, r in enumerate(rows[1:], start=2):
        if not r:
            continue
        w = np.zeros(N_AU)
        try:
            for j, targets in cols.items():
                for t in targets:
                    w[AU_INDEX[t]] = float(r[j])
        except (ValueError, IndexError):
            raise NfrError(f"line {i}: not a number or missing column", path) from None
        out.append(w)
        frames.append(r[fcol] if fcol is not None else str(len(frames)))
    return np.array(out).reshape(-1, N_AU), frames


def read_livelink(path: str | Path) -> tuple[np.ndarray, list[str]]:
    """Read a Live Link Face CSV: ((N, 53) ICT weights, timecodes)."""
    path = Path(path)
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    if len(rows) < 2:
        raise NfrError("Live Link CSV has no frames", path)
    header = [h.strip() for h in rows[0]]
    lower = [h.lower() for h in header]
    arkit_cols = [(j, h) for j, h in enumerate(header) if h.lower() in {a.lower() for a in ARKIT_NAMES}]
    if len(arkit_cols) < 10:
        raise NfrError("not a Live Link Face CSV (too few ARKit blendshape columns)", path)
    tc = lower.index("timecode") if "timecode" in lower else None
    data, frames = [], []
    for i, r in enumerate(rows[1:], start=2):
        if not r:
            continue
        try:
            data.append([float(r[j]) for j, _ in arkit_cols])
        except (ValueError, IndexError):
            raise NfrError(f"line {i}: not a number or missing column", path) from None
        frames.append(r[tc] if tc is not None else str(len(frames)))
    w = arkit_to_ict(np.array(data).reshape(-1, len(arkit_cols)), [h for _, h in arkit_cols])
    return w, frames


def write_livelink(path: str | Path, weights: np.ndarray, fps: float = 30.0,
                   frames: list[str] | None = None) -> None:
    """Write (N, 53) ICT weights as a Live Link Face CSV (head/eye angles 0)."""
    arkit = ict_to_arkit(np.atleast_2d(weights))
    buf = _io.StringIO()
    wr = csv.writer(buf)
    wr.writerow(["Timecode", "BlendShapeCount", *ARKIT_NAMES, *_LIVELINK_TAIL])
    for i, row in enumerate(arkit):
        if frames is not None and ":" in str(frames[i]):
            tc = str(frames[i])
        else:
            t = i / fps
            h, m, s = int(t // 3600), int(t // 60) % 60, int(t) % 60
            fr = int(round((t - int(t)) * fps))
            tc = f"{h:02d}:{m:02d}:{s:02d}:{fr:02d}.000"
        wr.writerow([tc, len(ARKIT_NAMES) + len(_LIVELINK_TAIL),
                     *(f"{x:.10f}" for x in row), *(["0.0"] * len(_LIVELINK_TAIL))])
    write_text(Path(path), buf.getvalue())


#: frame rates a recording's measured rate snaps to (when within 1 %; phones drift a little)
STANDARD_FPS = (24.0, 25.0, 30.0, 48.0, 50.0, 60.0, 90.0, 120.0)


def timecode_seconds(timecodes: list[str], rate: float | None = None) -> np.ndarray:
    """Live Link timecodes ``HH:MM:SS:FF.fff`` (frame FF plus a sub-frame fraction) -> seconds (N,).

    ``rate``: the timecode's frames per second; by default read off the recording (the largest FF
    before a second rolls over, + 1, snapped to 24/25/30/50/60), else 60 as Live Link Face writes.
    Raises ValueError when a timecode does not parse.
    """
    parts = []
    for tc in timecodes:
        hh, mm, ss, ff = str(tc).strip().split(":")
        parts.append((int(hh), int(mm), int(ss), float(ff)))
    p = np.array(parts, np.float64).reshape(-1, 4)
    if rate is None:
        rate = 60.0
        sec = p[:, 0] * 3600 + p[:, 1] * 60 + p[:, 2]
        roll = np.flatnonzero(np.diff(sec) != 0)
        if len(p) and p[:, 3].max() < 30 and len(roll):
            top = float(np.floor(p[roll, 3]).max()) + 1
            rate = min((24.0, 25.0, 30.0, 50.0, 60.0), key=lambda r: abs(r - top))
    return p[:, 0] * 3600 + p[:, 1] * 60 + p[:, 2] + p[:, 3] / rate


def recording_fps(timecodes: list[str], default: float = 30.0) -> float:
    """The frame rate of a recording from its timecodes: frames over duration, snapped to the
    nearest :data:`STANDARD_FPS` when within 1 % (else the measured rate, 3 decimals); ``default`` when the timecodes say nothing
    (no timecodes, one frame, unparsable or not increasing)."""
    try:
        t = timecode_seconds(timecodes)
    except ValueError:
        return default
    if len(t) < 2:
        return default
    span = t[-1] - t[0]
    if span < -43200:  # recorded across midnight
        span += 86400
    if not span > 0:
        return default
    fps = (len(t) - 1) / span
    best = min(STANDARD_FPS, key=lambda s: abs(s - fps))
    return best if abs(best - fps) <= 0.01 * best else round(fps, 3)
