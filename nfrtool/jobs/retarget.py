"""What users come for: retarget, encode (inverse rig), rig, animate, blendshapes.

Every function takes meshes in the user's own frame, units and vertex order, moves them
into the model's canonical frame (standardization: centimetres, centred, looking +z, up +y,
interior parts set aside, eyes and mouth cut), runs a backend there and maps results back:
outputs keep the user's full vertex order and UVs; vertices that standardization set aside
(eyeballs, teeth, inner mouth, eyelashes) follow the nearest kept surface point.

Back ends (``method``) live in :mod:`nfrtool.backends` (registry, the ``auto`` preference with the
measurements behind it); the frame maps in :mod:`nfrtool.frame`. :func:`retarget_arrays` is the
array-level API beside the file jobs.
"""
from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nfrtool.backends import make_backend  # noqa: F401  (public re-export)
from nfrtool.backends.base import CODE_SIZE, Backend, MotionBackend
from nfrtool.core.errors import MeshError, NfrError, UsageError
from nfrtool.core.fs import remove_stale_temps
from nfrtool.core.paths import PACKAGE_MODEL  # noqa: F401  (public re-export)
from nfrtool.core.progress import info, progress_bar, warn
from nfrtool.exchange.mesh import Mesh, read_mesh, write_mesh
from nfrtool.exchange.names import AU_NAMES, N_AU
from nfrtool.exchange.rigfile import is_rig_file
from nfrtool.exchange.sequence import BackgroundWriter, check_writable, output_paths, read_sequence, resolve_inputs
from nfrtool.jobs.batch import BatchOptions, check_scheduler, run_batch
from nfrtool.jobs.options import JobOptions
from nfrtool.standardize.axes import Pose, axes_rotation
from nfrtool.standardize.frame import CanonicalFrame, Prepared, prepare, prepare_sequence  # noqa: F401  (public re-export)


@dataclass(frozen=True)
class StreamParams:
    """How the retarget loop streams frames: ``motion_run`` frames per call of a back end that carries the
    motion (a subspace solve, ``TransferParams.subspace``, sees runs that long), ``write_ahead`` computed
    runs waiting for the writer thread at most (memory: write_ahead x run x target vertices x 24 bytes)."""

    motion_run: int = 64
    write_ahead: int = 2


STREAM = StreamParams()


def __getattr__(name: str):
    """The back-end classes moved to :mod:`nfrtool.backends`; old imports keep working."""
    if name in ("NFRBackend", "NFRTarget"):
        from nfrtool.backends import nfr

        return getattr(nfr, name)
    if name in ("RigBackend", "RigTarget"):
        from nfrtool.backends import rig

        return getattr(rig, name)
    raise AttributeError(name)


# --------------------------------------------------------------------------- commands as functions


def _mesh_outputs(inputs: list[Path], out: Path, suffix: str) -> list[Path]:
    if len(inputs) == 1 and out.suffix.lower() in (".obj", ".ply"):
        return [out]
    if out.suffix.lower() in (".obj", ".ply"):
        raise UsageError(f"{out}: several frames need an output folder, not a file")
    return output_paths(inputs, out, suffix=suffix)


def _suffix(m: Mesh) -> str:
    return m.path.suffix.lower() if m.path is not None and m.path.suffix.lower() in (".obj", ".ply") else ".obj"


def standardized_entry(frame: CanonicalFrame, path: str | Path | None) -> dict:
    """The report's entry for one standardized (or not) mesh: ``mesh``, ``standardized``, ``pose``
    (front/up in the mesh's axes), ``confidence`` (0..1), ``units`` (None/None when not standardized),
    ``landmarks`` (source, detector score, residual cm) and ``lips_split`` (sealed lips split: the outputs
    then carry ``added_vertices`` more vertices, after the input's)."""
    s = frame.summary()
    out = {"mesh": None if path is None else str(path), "standardized": bool(s.get("standardized")),
           "pose": s.get("pose"), "confidence": s.get("confidence"), "units": frame.report.get("units")}
    if s.get("standardized"):
        split = frame.report.get("lips_split") or {}
        out["landmarks"] = s.get("landmarks")
        out["lips_split"] = bool(split.get("split", False))
        if split.get("split"):
            out["added_vertices"] = int(split.get("added_vertices", 0))
        elif split.get("reason"):
            out["lips_split_reason"] = split["reason"]
    return out


def output_axes(frame: CanonicalFrame, pose: Pose) -> tuple[np.ndarray | None, dict]:
    """(the rotation (3, 3) from the mesh's axes to up +Y, front +Z, or None; the report's ``axes``).

    The axes are the pose standardization found, else the ones given (``pose``, ``--front/--up``),
    else the canonical ones (an input given as already standardized)."""
    found = (frame.report.get("pose") or {}) if frame.report.get("standardized") else {}
    if found.get("front") and found.get("up"):
        front, up, source = found["front"], found["up"], "standardization"
    elif pose.fixed:
        front, up, source = pose.front, pose.up, "given"
    else:
        return None, {"front": "+z", "up": "+y", "source": "canonical"}
    R = axes_rotation(front, up)
    from nfrtool.exchange.gltf import axis_name

    return R, {"front": axis_name(R.T[:, 2]), "up": axis_name(R.T[:, 1]), "source": source}


@contextlib.contextmanager
def all_or_nothing(folder: Path | None = None) -> Iterator[list[Path]]:
    """Yield a list the caller appends each file it writes to; when the block fails, those files (and
    ``folder``, when this run made it and it is left empty) are removed: outputs are all there or none."""
    made = folder is not None and not folder.exists()
    written: list[Path] = []
    try:
        yield written
    except BaseException:
        for p in written:
            Path(p).unlink(missing_ok=True)
        if made:
            with contextlib.suppress(OSError):
                folder.rmdir()
        raise


def retarget(sources: list[str], target: str | Path, out: str | Path, method: str = "auto",
             model=None, facekit=None, standardize: bool = True, units: str = "auto",
             codes: str | Path | None = None, skip_existing: bool = False, batch: int = 16,
             source_neutral: str | Path | None = None, names: str | None = None, fps: float = 30.0,
             front: str | None = None, up: str | None = None, options: JobOptions | None = None) -> dict:
    """Transfer the expression of each source frame onto the neutral ``target``.

    ``front``/``up``: the axes the faces look along and point up in the input files ('+z', '-y', ...),
    for source and target alike; by default standardization finds them. ``options``: all the shared
    options as one :class:`~nfrtool.jobs.options.JobOptions` (it replaces method ... up, batch, names, fps).

    ``source_neutral``: the source subject's neutral (same topology as the frames); the rig
    back end then reads the expressions relative to it (recommended for single frames); a back
    end that carries motion (``transfer``) transfers each frame's deformation relative to it
    (without it, the neutral is estimated from all frames).

    Writes meshes in the target's topology (full vertex order, UVs) to ``out`` (a file
    for one frame, else a folder mirroring the source names); ``codes`` writes the AU
    weights found per frame (CSV/JSON by suffix).

    ``out`` a ``.glb`` / ``.usda`` / ``.usdc`` / ``.fbx``: one animated file instead — the target's
    53 blendshapes (named ``names``: ``arkit`` by default, or ``ict``) driven by the weights found,
    one key per source frame at ``fps``.
    """
    from nfrtool.exchange.weights import write_weights

    t0 = time.perf_counter()
    opts = JobOptions.of(options, method=method, model=model, facekit=facekit, standardize=standardize, units=units,
                         front=front, up=up, batch=batch, names=names, fps=fps)
    backend = opts.backend("retarget")
    opts.check_components([out])  # usd-core / Blender / the landmark models, before any work
    src_paths = resolve_inputs(sources)
    tgt = read_mesh(target)
    if is_rig_file(out):
        return _retarget_rig_file(backend, src_paths, target, tgt, out, codes, t0, source_neutral, opts)
    outs = _mesh_outputs(src_paths, Path(out), _suffix(tgt))
    todo = [i for i, p in enumerate(outs) if not (skip_existing and p.exists())]
    check_writable([*(outs[i] for i in todo), *([codes] if codes else [])], kind="file")  # before any write
    remove_stale_temps([outs[i] for i in todo])  # what a killed run left half-written
    # resuming without --codes: read and encode only frame 0 (it fixes the standardization and the
    # encoder's operators, as in a full run) and the missing frames; no target preparation when none is
    # (a back end that carries motion and must estimate the source neutral reads every frame, so a
    # resumed run estimates the same neutral)
    carries = carries_motion(backend)
    every = codes or (carries and source_neutral is None and todo)
    need = list(range(len(src_paths))) if every else sorted({0, *todo})
    clock = {"read_s": time.perf_counter()}
    first, frames = read_sequence([src_paths[i] for i in need], progress=True)
    clock["standardize_s"] = time.perf_counter()
    clock["read_s"] = clock["standardize_s"] - clock["read_s"]
    sp, src_canon, neutral = _prepare_source(first, frames, source_neutral, opts)
    tp = opts.prepare(tgt)
    tgt = tp.user  # the split mesh where its sealed lips were split
    clock["standardize_s"] = time.perf_counter() - clock["standardize_s"]
    pos = {i: k for k, i in enumerate(need)}

    def write_run(idx: list[int], canon: np.ndarray) -> None:
        user = tp.to_user(canon)
        for k, j in enumerate(idx):
            write_mesh(outs[need[j]], tgt.with_vertices(user[k]))

    z = np.zeros((len(src_paths), CODE_SIZE))
    with BackgroundWriter(STREAM.write_ahead) as writer:  # a run is written while the next one is computed
        z[need], motion = retarget_canonical(
            backend, src_canon, sp.faces, tp.vertices, tp.faces, neutral=neutral, todo=[pos[i] for i in todo],
            codes=bool(codes), batch=opts.batch, emit=lambda idx, canon: writer.submit(lambda: write_run(idx, canon)),
            timings=clock, target_landmarks=tp.landmarks())
        t = time.perf_counter()
    clock["frames_s"] += time.perf_counter() - t  # the last run's writing
    if codes:
        write_weights(codes, z[:, :N_AU], frames=[p.stem for p in src_paths], names=opts.names or "ict")
    dt = time.perf_counter() - t0
    return {"command": "retarget", "method": backend.name, "motion": motion, **_estimate(backend, source_neutral),
            "frames": len(src_paths), "written": len(todo),
            "timings": _timings(clock, dt, len(todo)),
            "skipped": len(outs) - len(todo), "target": str(target), "seconds": round(dt, 3),
            **_io(src_paths, target, source_neutral, [*(outs[i] for i in todo), *([codes] if codes else [])]),
            "standardization": _entries(sp, src_paths[0] if source_neutral is None else source_neutral, tp, target),
            "source_standardization": sp.report, "target_standardization": tp.report,
            "summary": f"retargeted {len(todo)} frame(s) onto {Path(target).name} with {backend.name} in {dt:.1f} s"}


def _timings(clock: dict, seconds: float, frames: int) -> dict:
    """The report's ``timings``: the steps' seconds (read, standardize, fit, target, frames), the
    preparation (everything but the frames) and the cost per frame written (ms: solve or deform + write)."""
    out = {k: round(v, 3) for k, v in clock.items()}
    out["preparation_s"] = round(seconds - clock["frames_s"], 3)
    out["per_frame_ms"] = round(1000 * clock["frames_s"] / max(frames, 1), 2)
    return out


def _io(src_paths: list[Path], target, source_neutral, outputs: list) -> dict:
    """The report's ``inputs`` (sources, the target, the source neutral) and ``outputs`` (as strings)."""
    ins = [*map(str, src_paths), str(target), *([str(source_neutral)] if source_neutral is not None else [])]
    return {"inputs": ins, "outputs": [str(o) for o in outputs]}


def _estimate(backend, source_neutral) -> dict:
    """The report's ``neutral_estimate`` (its uncertainty, :meth:`TransferBackend.neutral_report`) when the
    back end estimated the source's neutral; {} otherwise."""
    est = backend.neutral_report() if source_neutral is None and carries_motion(backend) else None
    return {"neutral_estimate": est} if est else {}


def _entries(sp: CanonicalFrame, source, tp: CanonicalFrame, target) -> list[dict]:
    """The report's ``standardization``: the source (the mesh that fixed its frame) and the target."""
    return [standardized_entry(sp, source), standardized_entry(tp, target)]


def carries_motion(backend: Backend) -> bool:
    """Whether ``backend`` carries the source's motion itself (a :class:`MotionBackend` saying so)."""
    return isinstance(backend, MotionBackend) and bool(backend.carries_motion)


def retarget_canonical(backend: Backend, frames: np.ndarray, faces: np.ndarray, target_vertices: np.ndarray,
                       target_faces: np.ndarray, *, neutral: np.ndarray | None = None, todo: list[int] | None = None,
                       codes: bool = False, batch: int = 16, emit: Callable[[list[int], np.ndarray], None],
                       progress: bool = True, timings: dict | None = None,
                       target_landmarks: np.ndarray | None = None) -> tuple[np.ndarray, str]:
    """The retarget in the canonical frame (cm), shared by :func:`retarget` and :func:`retarget_arrays`.
    ``target_landmarks`` (68, 3): the target's landmarks (:meth:`CanonicalFrame.landmarks`), for its fit.

    ``frames`` (N, V, 3) of one subject sharing ``faces`` (F, 3), its ``neutral`` (V, 3) or None; the
    neutral target ``target_vertices`` (V', 3), ``target_faces`` (F', 3). ``todo``: the frames (positions
    in ``frames``) to carry over, default all (none: no target is prepared); each run of them goes to
    ``emit(positions, vertices (n, V', 3))``. ``codes``: encode even when the back end carries the motion.
    A back end that carries motion, given no neutral, estimates it; when the ICT rig explains the motion
    its weights drive the target instead. Returns (codes (N, CODE_SIZE), motion: ``codes``, ``transfer``
    or ``rig weights``); the codes are zeros where the motion was carried and ``codes`` is False.
    ``timings``: filled with the seconds of the fits (``fit_s``: encode, neutral estimate), the target's
    preparation (``target_s``) and the frames (``frames_s``: transfer or deform, and emit).
    """
    todo = list(range(len(frames))) if todo is None else list(todo)
    clock = timings if timings is not None else {}
    carries = carries_motion(backend)
    given = neutral
    z = np.zeros((len(frames), CODE_SIZE))
    t = time.perf_counter()
    have = not carries
    if have:
        z[:] = backend.encode(frames, faces, batch=batch, neutral=neutral)
    clock["fit_s"] = time.perf_counter() - t
    t = time.perf_counter()
    rig = backend.target(target_vertices, target_faces, landmarks=target_landmarks) if todo else None
    clock["target_s"] = time.perf_counter() - t
    motion = "transfer" if carries else "codes"
    t = time.perf_counter()
    if carries and todo and neutral is None:
        neutral = backend.estimate_neutral(frames, faces)
        if backend.rig_explains():  # ICT-made motion: the rig's weights carry it exactly
            info(f"the ICT rig explains the source motion (residual {10 * backend.last_estimate['rig_residual_cm']:.3f} mm): "
                 "its weights drive the target (give --source-neutral to transfer the motion itself)")
            carries, motion, have = False, "rig weights", True
            est = backend.estimate_codes(len(frames), frames)  # the estimate's fit, held fixed, reads every frame
            z[:] = est if est is not None else backend.encode(frames, faces, batch=batch)
    if codes and not have:  # the codes of motion that is carried: the rig fit's, as without an estimate
        z[:] = backend.encode(frames, faces, batch=batch, neutral=given)
    clock["fit_s"] += time.perf_counter() - t
    if carries and todo:  # the source's one-time work (its correspondence to the target): preparation, not frames
        t = time.perf_counter()
        backend.transfer(neutral, frames[:0], faces, rig, progress=False)
        clock["target_s"] += time.perf_counter() - t
    # a back end that carries motion gets runs of frames at once (each written while the next is solved)
    step = max(batch, STREAM.motion_run) if carries else batch
    runs = range(0, len(todo), step)
    t = time.perf_counter()
    for s in progress_bar(runs, desc="retarget", total=len(runs)) if progress else runs:
        idx = todo[s:s + step]
        emit(idx, backend.transfer(neutral, frames[idx], faces, rig, progress=False) if carries else rig.deform(z[idx]))
    clock["frames_s"] = time.perf_counter() - t
    return z, motion


def _retarget_rig_file(backend, src_paths: list[Path], target: str | Path, tgt: Mesh, out: str | Path,
                       codes: str | Path | None, t0: float, source_neutral, opts: JobOptions) -> dict:
    """:func:`retarget` into one animated rig file (``out`` a .glb / .usd* / .fbx): the target's
    blendshapes keyed by the weights found per source frame; returns the report."""
    from nfrtool.exchange.weights import write_weights

    check_writable([out, *([codes] if codes else [])], kind="file")
    first, frames = read_sequence(src_paths, progress=True)
    sp, src_canon, neutral = _prepare_source(first, frames, source_neutral, opts)
    tp = opts.prepare(tgt)
    tgt = tp.user  # the split mesh where its sealed lips were split
    z = backend.encode(src_canon, sp.faces, batch=opts.batch, neutral=neutral)
    rep = _write_rig(out, tgt, tp, backend.target(tp.vertices, tp.faces, landmarks=tp.landmarks()), backend.name,
                     names=opts.names, animation=z[:, :N_AU], fps=opts.fps, pose=opts.pose, eyes=opts.eyes)
    if codes:
        write_weights(codes, z[:, :N_AU], frames=[p.stem for p in src_paths], names=opts.names or "ict")
    dt = time.perf_counter() - t0
    return {"command": "retarget", "method": backend.name, "frames": len(src_paths), "written": 1,
            "skipped": 0, "target": str(target), "seconds": round(dt, 3), **rep,
            **_io(src_paths, target, source_neutral, [out, *([codes] if codes else [])]),
            "standardization": _entries(sp, src_paths[0] if source_neutral is None else source_neutral, tp, target),
            "source_standardization": sp.report, "target_standardization": tp.report,
            "summary": f"retargeted {len(src_paths)} frame(s) onto {Path(target).name} as one animated "
                       f"{Path(out).suffix[1:]} ({rep['fps']:g} fps) with {backend.name} in {dt:.1f} s"}


def _prepare_source(first: Mesh, frames: np.ndarray, neutral_path: str | Path | None, opts: JobOptions
                    ) -> tuple[CanonicalFrame, np.ndarray, np.ndarray | None]:
    """A subject's frames (N, V, 3) in the canonical frame, and its neutral there (or None).

    With the subject's neutral (same topology as ``first``), the standardization (transform and
    cut) is computed on the neutral and applied to every frame: an expressive first frame (open
    mouth, raised brows) is a worse guide to where the face is. Without, the first frame decides.
    """
    if neutral_path is None:
        sp, canon = opts.prepare_sequence(first, frames)
        return sp, canon, None
    m = read_mesh(neutral_path)
    if m.n_vertices != first.n_vertices or not np.array_equal(m.faces, first.faces):
        raise MeshError(f"neutral topology ({m.n_vertices} vertices) differs from the frames' "
                        f"({first.n_vertices})", neutral_path)
    sp, canon = opts.prepare_sequence(m, frames)
    return sp, canon, sp.to_canonical(m.vertices)


def encode(meshes: list[str], out: str | Path, method: str = "auto", model=None, facekit=None,
           standardize: bool = True, units: str = "auto", extended: bool = False, fmt: str = "csv",
           fps: float = 30.0, neutral: str | Path | None = None, names: str | None = None,
           front: str | None = None, up: str | None = None, options: JobOptions | None = None,
           batch: BatchOptions | None = None) -> dict:
    """Inverse rig: the 53 named weights (and with ``extended`` the 75 learned extras) per mesh.

    ``batch`` (:class:`~nfrtool.jobs.batch.BatchOptions`): meshes of different topologies (one subject
    each) are fitted by worker processes or a Dask cluster (one back end per worker), the same codes.

    ``front``/``up``: the meshes' face axes ('+z', '-y', ...); by default standardization finds them.
    ``options``: the shared options as one :class:`~nfrtool.jobs.options.JobOptions` (replaces method ... up,
    names, fps).

    ``neutral``: the subject's neutral mesh (same topology): expressions are read relative to it.
    ``names``: CSV/JSON columns ``ict`` (53, default) or ``arkit`` (52; Live Link files are always ARKit).
    """
    from nfrtool.exchange.weights import write_livelink, write_weights

    t0 = time.perf_counter()
    opts = JobOptions.of(options, method=method, model=model, facekit=facekit, standardize=standardize, units=units,
                         front=front, up=up, names=names, fps=fps)
    backend = opts.backend("encode")
    check_writable([out], kind="file")
    opts.check_components()
    check_scheduler(batch or BatchOptions())
    if extended and backend.name != "nfr":
        raise UsageError("extended codes: the 75 learned entries exist only for the nfr back end")
    paths = resolve_inputs(meshes)
    try:
        first, frames = read_sequence(paths, progress=True)
        groups = [(list(range(len(paths))), first, frames)]
    except NfrError as exc:
        groups = []  # unrelated meshes: one at a time
        for i, p in enumerate(paths):
            m = read_mesh(p)  # a broken file still fails here, naming itself
            groups.append(([i], m, m.vertices[None]))
        warn(f"{len(paths)} meshes do not share one topology ({exc.problem}): each is standardized and fitted "
             "as its own subject; give one subject's frames in one topology to fit them jointly")
    z = np.zeros((len(paths), CODE_SIZE))
    entries = []
    for (idx, _, _), row in zip(groups, _encode_groups(groups, paths, neutral, opts, backend, batch or BatchOptions())):
        z[idx] = row["codes"]
        entries.append(row["entry"])
    if fmt == "livelink":
        write_livelink(out, z[:, :N_AU], fps=opts.fps)
    else:
        write_weights(out, z[:, :N_AU], frames=[p.stem for p in paths], extra=z[:, N_AU:] if extended else None,
                      names=opts.names or "ict")
    top = [AU_NAMES[j] for j in np.argsort(-z[:, :N_AU].mean(0))[:3]]
    return {"command": "encode", "method": backend.name, "meshes": len(paths), "output": str(out),
            "inputs": [*map(str, paths), *([str(neutral)] if neutral is not None else [])], "outputs": [str(out)],
            "standardization": entries, "seconds": round(time.perf_counter() - t0, 3),
            "summary": f"encoded {len(paths)} mesh(es) into {out} (most active: {', '.join(top)})"}


def _encode_groups(groups: list, paths: list[Path], neutral, opts: JobOptions, backend: Backend,
                   batch: BatchOptions) -> list[dict]:
    """Per group (positions, first Mesh, frames (n, V, 3)) of :func:`encode`, its :func:`encode_group`
    row: in this process with ``backend``, or by ``batch``'s workers when there are several groups."""
    items = [(str(paths[idx[0]]), m, fr) for idx, m, fr in groups]
    if len(groups) < 2 or (int(batch.jobs) <= 1 and batch.scheduler is None):
        return [encode_group(opts, neutral, item, backend=backend) for item in items]
    from functools import partial

    # (the options' FaceKit pickles as its path: each worker loads its own)
    return run_batch(partial(encode_group, opts, neutral), items, batch, desc="encode", command="encode")


#: per process: the back end a worker of a parallel encode made (one at a time)
_WORKER_BACKENDS: dict[tuple, Backend] = {}


def encode_group(opts: JobOptions, neutral, item: tuple, backend: Backend | None = None) -> dict:
    """One subject's codes: ``item`` = (its first path, first Mesh, frames (n, V, 3)); standardized (on
    ``neutral``, a path, when given) and encoded by ``backend`` (None: ``opts``'s, made once per process).
    Returns ``{"input", "ok", "codes" (n, CODE_SIZE), "entry"}``; bad data raises naming the file."""
    path, m, fr = item
    if backend is None:
        key = (opts.method, str(opts.model), str(opts.facekit.path))
        if key not in _WORKER_BACKENDS:
            _WORKER_BACKENDS.clear()
            _WORKER_BACKENDS[key] = opts.backend("encode")
        backend = _WORKER_BACKENDS[key]
    p, canon, nc = _prepare_source(m, fr, neutral, opts)
    return {"input": path, "ok": True, "codes": backend.encode(canon, p.faces, neutral=nc),
            "entry": standardized_entry(p, path if neutral is None else neutral)}


def rig_frames(target: str | Path, weights: np.ndarray, out: str | Path, frame_names: list[str],
               method: str = "auto", model=None, facekit=None, standardize: bool = True,
               units: str = "auto", skip_existing: bool = False, batch: int = 16,
               names: str | None = None, fps: float = 30.0, front: str | None = None, up: str | None = None,
               options: JobOptions | None = None) -> dict:
    """Deform a neutral target by AU weights (N, 53) and write one mesh per frame.

    ``front``/``up``: the target's face axes ('+z', '-y', ...); by default standardization finds them.
    ``options``: the shared options as one :class:`~nfrtool.jobs.options.JobOptions` (replaces method ... up,
    batch, names, fps).

    ``out`` a ``.glb`` / ``.usda`` / ``.usdc`` / ``.fbx``: one file instead — the target's 53
    blendshapes (named ``names``: ``arkit`` by default, or ``ict``) with the weights as a pose
    (one frame) or as an animation at ``fps`` (several).
    """
    t0 = time.perf_counter()
    opts = JobOptions.of(options, method=method, model=model, facekit=facekit, standardize=standardize, units=units,
                         front=front, up=up, batch=batch, names=names, fps=fps)
    backend = opts.backend("rig")
    tgt = read_mesh(target)
    out = Path(out)
    head = {"command": "rig", "method": backend.name, "inputs": [str(target)]}
    if is_rig_file(out):
        if skip_existing and out.exists():
            return {**head, "frames": len(weights), "written": 0, "skipped": 1, "outputs": [], "standardization": [],
                    "seconds": 0.0, "summary": f"{out} exists; skipped"}
        check_writable([out], kind="file")
        opts.check_components([out])
        tp = opts.prepare(tgt)
        tgt = tp.user  # the split mesh where its sealed lips were split
        w = np.asarray(weights, np.float64)
        one = len(w) == 1
        rep = _write_rig(out, tgt, tp, backend.target(tp.vertices, tp.faces, landmarks=tp.landmarks()), backend.name,
                         names=opts.names, weights=w[0] if one else None, animation=None if one else w,
                         fps=opts.fps, pose=opts.pose, eyes=opts.eyes)
        dt = time.perf_counter() - t0
        what = "a posed rig" if one else f"{len(w)} frames at {opts.fps:g} fps"
        return {**head, "frames": len(w), "written": 1, "skipped": 0, "outputs": [str(out)],
                "seconds": round(dt, 3), **rep, "standardization": [standardized_entry(tp, target)],
                "target_standardization": tp.summary(),
                "summary": f"wrote {out} ({what}) of {Path(target).name} with {backend.name} in {dt:.1f} s"}
    suffix = _suffix(tgt)
    if len(weights) == 1 and out.suffix.lower() in (".obj", ".ply"):
        outs = [out]
    elif out.suffix.lower() in (".obj", ".ply"):
        raise UsageError(f"{out}: several frames need an output folder, not a file")
    else:
        outs = [out / f"{n}{suffix}" for n in frame_names]
    todo = [i for i, p in enumerate(outs) if not (skip_existing and p.exists())]
    check_writable([outs[i] for i in todo], kind="file")  # before any write
    opts.check_components()
    remove_stale_temps([outs[i] for i in todo])  # what a killed run left half-written
    tp = opts.prepare(tgt)
    tgt = tp.user  # the split mesh where its sealed lips were split
    # nothing missing: no target preparation
    rig = backend.target(tp.vertices, tp.faces, landmarks=tp.landmarks()) if todo else None
    step = opts.batch

    def write_run(idx: list[int], user: np.ndarray) -> None:
        for k, i in enumerate(idx):
            write_mesh(outs[i], tgt.with_vertices(user[k]))

    with BackgroundWriter(STREAM.write_ahead) as writer:  # a batch is written while the next one is deformed
        for s in progress_bar(range(0, len(todo), step), desc="rig", total=(len(todo) + step - 1) // step):
            idx = todo[s:s + step]
            user = tp.to_user(rig.deform(weights[idx]))
            writer.submit(lambda idx=idx, user=user: write_run(idx, user))
    dt = time.perf_counter() - t0
    return {**head, "frames": len(outs), "written": len(todo), "skipped": len(outs) - len(todo),
            "outputs": [str(outs[i]) for i in todo], "seconds": round(dt, 3),
            "standardization": [standardized_entry(tp, target)], "target_standardization": tp.summary(),
            "summary": f"wrote {len(todo)} frame(s) of {Path(target).name} with {backend.name} in {dt:.1f} s"}


def blendshapes(target: str | Path, out: str | Path, method: str = "auto", model=None, facekit=None,
                standardize: bool = True, units: str = "auto", glb: bool = True, names: str | None = None,
                formats: tuple[str, ...] | list[str] = ("glb",), front: str | None = None,
                up: str | None = None, options: JobOptions | None = None) -> dict:
    """The blendshapes of a neutral face: one OBJ per shape + neutral.obj (+ one rig file per format).

    ``front``/``up``: the target's face axes ('+z', '-y', ...); by default standardization finds them.
    ``options``: the shared options as one :class:`~nfrtool.jobs.options.JobOptions` (replaces method ... up,
    names).

    ``names``: ``ict`` (53 shapes) or ``arkit`` (52: ``browInnerUp``/``cheekPuff`` merged, an empty
    ``tongueOut``); by default the OBJs get ICT names and the rig files ARKit names.
    ``formats``: rig files ``<stem>_blendshapes.<fmt>`` for ``glb``, ``usda``, ``usdc``, ``fbx`` (Blender):
    their optional components are checked before any work, and when a writer fails midway what this
    run wrote is removed (all the files or none).
    """
    t0 = time.perf_counter()
    opts = JobOptions.of(options, method=method, model=model, facekit=facekit, standardize=standardize, units=units,
                         front=front, up=up, names=names)
    names = opts.names
    backend = opts.backend("blendshapes")
    out = Path(out)
    if out.suffix:
        raise UsageError(f"{out}: blendshapes are written into a folder")
    formats = list(formats) if glb else []
    for fmt in formats:
        if not is_rig_file(f"x.{fmt}"):
            raise UsageError(f"rig file format {fmt}: use glb, usda, usdc or fbx")
    check_writable([out], kind="dir")
    rig_paths = [out / f"{Path(target).stem}_blendshapes.{fmt}" for fmt in formats]
    opts.check_components(rig_paths)  # every format's component, before any work: all formats or none
    tgt = read_mesh(target)
    tp = opts.prepare(tgt)
    tgt = tp.user  # the split mesh where its sealed lips were split
    rig = backend.target(tp.vertices, tp.faces, landmarks=tp.landmarks())
    deltas = tp.shape_deltas(rig.blendshapes(), eyes=opts.eyes == "rotate")  # (53, V, 3) user frame
    report = {"command": "blendshapes", "method": backend.name, "inputs": [str(target)], "names": names or "ict",
              "output": str(out), "standardization": [standardized_entry(tp, target)],
              "target_standardization": tp.summary()}
    with all_or_nothing(out) as written:  # a writer failing midway: nothing of this run stays
        report["shapes"] = _write_shape_meshes(out, tgt, deltas, names or "ict", written)
        for k, path in enumerate(rig_paths):  # (with --names arkit the OBJs already said that tongueOut is empty)
            rep = _write_rig(path, tgt, tp, rig, backend.name, names=names, deltas=deltas,
                             warn_tongue=k == 0 and names != "arkit", pose=opts.pose)
            written.append(path)
            report.setdefault("files", []).append(rep["file"])
            report.setdefault("glb", rep["file"]) if path.suffix == ".glb" else None
            report["axes"] = rep["axes"]
    dt = time.perf_counter() - t0
    report["outputs"] = [str(p) for p in written]
    report["seconds"] = round(dt, 3)
    report["summary"] = (f"wrote {report['shapes']} blendshapes of {Path(target).name} into {out}/ with "
                         f"{backend.name} in {dt:.1f} s")
    return report


def _write_shape_meshes(out: Path, tgt: Mesh, deltas: np.ndarray, names: str, written: list[Path]) -> int:
    """``out/neutral.<ext>`` and one mesh per shape (``names``: ict|arkit) of the user-frame ``deltas``
    (53, V, 3), each appended to ``written`` once written (atomically); returns the number of shapes."""
    from nfrtool.exchange.names import shapes_for_names

    suffix = _suffix(tgt)
    d_obj, obj_names = shapes_for_names(deltas, names)
    write_mesh(out / f"neutral{suffix}", tgt)
    written.append(out / f"neutral{suffix}")
    for j, name in enumerate(progress_bar(obj_names, desc="blendshapes")):
        write_mesh(out / f"{name}{suffix}", tgt.with_vertices(tgt.vertices + d_obj[j]))
        written.append(out / f"{name}{suffix}")
    return len(obj_names)


def _write_rig(out: str | Path, tgt: Mesh, tp: CanonicalFrame, rig, method: str, *, names: str | None,
               weights: np.ndarray | None = None, animation: np.ndarray | None = None, fps: float = 30.0,
               deltas: np.ndarray | None = None, warn_tongue: bool = True, pose: Pose | None = None,
               eyes: str = "rotate") -> dict:
    """One rig file (:func:`nfrtool.exchange.rigfile.write_rig_file`) of the target: its 53 blendshapes in
    the user's frame, ARKit-named unless ``names`` says ``ict``, with a pose or an animation (ICT weights),
    in the format's axes (:func:`output_axes`: the pose standardization found, or ``pose``); ``eyes``:
    ``rotate`` (eyeLook* turn the eyeballs) or ``skull`` (:meth:`CanonicalFrame.shape_deltas`)."""
    from nfrtool.exchange.rigfile import describe_axes, write_rig_file
    from nfrtool.exchange.units import UNIT_TO_CM

    if deltas is None:
        deltas = tp.shape_deltas(rig.blendshapes(), eyes=eyes == "rotate")
    if method != "rig" and (weights is not None or animation is not None):
        info(f"{Path(out).name}: the file blends the 53 {method} blendshapes linearly (the OBJ frames of "
             f"--method {method} can differ where the model is not linear in the weights)")
    unit = tp.report.get("units")
    axes, axes_report = output_axes(tp, pose or Pose())
    write_rig_file(out, tgt, deltas, names=names or "arkit", weights=weights, animation=animation, fps=fps,
                   unit_m=UNIT_TO_CM[unit] / 100.0 if unit in UNIT_TO_CM else None, warn_tongue=warn_tongue,
                   axes=axes)
    take = None if animation is None else {"start": 0, "end": int(len(animation)) - 1, "fps": float(fps)}
    return {"file": str(out), "names": names or "arkit", "fps": float(fps), "bytes": Path(out).stat().st_size,
            "axes": {"input": axes_report, **describe_axes(out, axes)}, "take": take}


# --------------------------------------------------------------------------- array-level API


def retarget_arrays(source_frames: np.ndarray, source_faces: np.ndarray, target_vertices: np.ndarray,
                    target_faces: np.ndarray, method: str = "auto", *, source_neutral: np.ndarray | None = None,
                    model=None, facekit=None, standardize: bool = True, units: str = "auto",
                    batch: int = 16, front: str | None = None, up: str | None = None,
                    options: JobOptions | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Arrays in, arrays out: the expression of each source frame on the neutral target.

    ``front``/``up``: the face axes of both inputs ('+z', '-y', ...); by default standardization finds them.

    source_frames: (N, V, 3) float, one subject, sharing ``source_faces`` (F, 3);
    target_vertices: (V', 3) float, a neutral face with ``target_faces`` (F', 3); any units
    (``units``: mm|cm|m|auto), any frame when ``standardize``; ``source_neutral``: (V, 3), the
    source subject's neutral (recommended for a few frames).
    Returns ``(frames, codes)``: (N, V', 3) float64 in the target's own frame and units, and
    the (N, CODE_SIZE) expression codes (first 53: the named AU weights; zeros for a back end that
    carries motion directly, ``transfer``, unless the ICT rig explains the motion: its weights then
    drive the target, as in :func:`retarget`; both run :func:`retarget_canonical`).
    """
    frames = np.asarray(source_frames, np.float64)
    if frames.ndim == 2:
        frames = frames[None]
    src = Mesh(frames[0], np.asarray(source_faces, np.int64))
    tgt = Mesh(np.asarray(target_vertices, np.float64), np.asarray(target_faces, np.int64))
    opts = JobOptions.of(options, method=method, model=model, facekit=facekit, standardize=standardize, units=units,
                         front=front, up=up, batch=batch)
    backend = opts.backend("retarget")
    opts.check_components()
    sp, canon = opts.prepare_sequence(src, frames)
    tp = opts.prepare(tgt)
    tgt = tp.user  # the split mesh where its sealed lips were split
    neutral = None if source_neutral is None else sp.to_canonical(np.asarray(source_neutral, np.float64))
    out = np.empty((len(canon), len(tp.vertices), 3))

    def keep(idx: list[int], v: np.ndarray) -> None:
        out[idx] = v

    z, _ = retarget_canonical(backend, canon, sp.faces, tp.vertices, tp.faces, neutral=neutral, batch=opts.batch,
                              emit=keep, progress=False, target_landmarks=tp.landmarks())
    return tp.to_user(out), z
