"""Face landmarks on an arbitrary 3D head mesh via MediaPipe's BlazeFace + Face Mesh models.

Pipeline (all on CPU, headless):

1. Render the mesh (grey Lambert, headlight, perspective camera framing its bounding
   sphere) from the 6 axis directions; rotate each image in-plane by 0/90/180/270 degrees
   (24 candidate views for the 24 axis conventions).
2. Run the BlazeFace short-range detector (128x128 input) on each; keep the best score.
   Below ``LandmarkParams.min_score`` in every view -> :class:`LandmarkError`.
3. Crop the best detection (square, 1.5x the box, rotated so the eye line is horizontal)
   to 192x192 and run the 468-point Face Mesh landmark model.
4. Lift each landmark pixel through the depth buffer to 3D and snap it to the closest
   point on the mesh's triangles.
5. front = normal of a plane fitted through the landmarks (towards the camera), up =
   mouth centre -> between the eyes, orthogonalised; optionally re-render from exactly
   that front/up and repeat steps 2-4 once (helps when the face points between axes).

Dependencies: numpy, scipy, pyrender (imported lazily after choosing a headless
``PYOPENGL_PLATFORM``: EGL, else OSMesa; an existing value is kept) and ``ai_edge_litert``.
Model files (Apache-2.0, Google MediaPipe) live in ``nfrtool/assets/landmarks/`` with their licence notice.

Landmark indices are MediaPipe's canonical 468-point Face Mesh topology; left/right are the
SUBJECT's own left/right (MediaPipe's "left eye" 263/362 appears on the image right of an
upright, non-mirrored frontal render).
"""
from __future__ import annotations

import math
import os
import sys
import threading
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy import ndimage

from nfrtool.core.errors import NfrError
from nfrtool.geometry.mesh import check_arrays
from nfrtool.geometry.proximity import Surface
from nfrtool.geometry.render import gl_platform, look_at, release_offscreen
from nfrtool.standardize.landmark_tables import MULTIPIE_68, MULTIPIE_LINES_68, NAMED_INDICES, SYMMETRIC_PAIRS

__all__ = ["LandmarkParams", "FaceLandmarks", "LandmarkError", "detect_face_landmarks", "NAMED_INDICES",
           "MULTIPIE_68", "MULTIPIE_LINES_68", "SYMMETRIC_PAIRS", "MODEL_DIR"]

MODEL_DIR = Path(__file__).resolve().parents[1] / "assets" / "landmarks"
DETECTOR_FILE = "face_detection_short_range.tflite"
LANDMARK_FILE = "face_landmark.tflite"
NUM_LANDMARKS = 468



class LandmarkError(NfrError):
    """Face landmarks could not be found (no face in any view): bad data, exit 1, one line naming
    the mesh."""


class LandmarkModelError(LandmarkError):
    """A landmark model file is missing or corrupt, or its runtime is not installed: one line naming
    the file."""


def runtime_available() -> bool:
    """Whether the LiteRT runtime (``ai-edge-litert``) that runs the landmark models is installed."""
    import importlib.util

    return importlib.util.find_spec("ai_edge_litert") is not None


@dataclass(frozen=True)
class LandmarkParams:
    """Tunables of :func:`detect_face_landmarks` (angles in degrees, sizes in pixels)."""

    image_size: int = 512                 # render size (px), square
    min_score: float = 0.65               # detector score (0..1) below which a view is refused; measured:
                                          # real faces' best view 0.80-0.94, sphere 0.58
    yfov_deg: float = 20.0                # vertical field of view of the perspective camera
    frame_margin: float = 1.05            # bounding-sphere radius multiplier framed by the view
    albedo: float = 0.7                   # grey Lambert albedo (0..1)
    background: float = 1.0               # background grey level (0..1)
    detector_size: int = 128              # BlazeFace short-range input (px)
    landmark_size: int = 192              # Face Mesh input (px)
    anchor_strides: tuple[int, ...] = (8, 16, 16, 16)   # SSD anchor layers of the short-range model
    raw_score_clip: float = 80.0          # clip of logits before the sigmoid (as MediaPipe, float32-safe)
    nms_iou: float = 0.3                  # boxes overlapping the best by more are averaged into it
    roi_scale: float = 1.5                # landmark crop edge / detector box long edge (~25 % margin)
    min_face_flag: float = 0.5            # landmark model's own face-presence score (0..1)
    min_detector_only_score: float = 0.8  # detector score needed to take the pose from its keypoints alone
    # second pass when no axis view's landmark model takes the face (stylised heads): the best
    # detector views re-rendered upright in each of 4 turns under other shadings (ambient, gain,
    # gamma of |n.l|); the view the landmark model is surest of is kept (its flag must reach
    # min_face_flag). Measured: the sloth dev head's flag 0.02 -> 0.79 on its upright view (next
    # best view 0.29); sphere, box, torus, capsule <= 0.03 in every view and shading.
    retry_min_score: float = 0.5          # detector score a view needs to be retried / kept there
    retry_axes: int = 2                   # distinct camera axes (best detector scores first) retried
    retry_shadings: tuple = ((0.15, 0.75, 1.0), (0.1, 0.8, 1.0), (0.15, 0.75, 1.5))
    refine: bool = True                   # re-render from the estimated front/up and redo the landmarks
    refine_min_gain: float = -0.05        # keep the refined pass unless its score drops by more
    snap_candidates: int = 16             # nearest triangles (by centroid) checked when snapping
    depth_edge_ratio: float = 0.02        # bilinear depth only if the 4 depths span < ratio x radius
    depth_outlier_ratio: float = 0.3      # hit depth off the model-depth fit by > ratio x face width: not visible
    plane_indices: tuple[int, ...] = ()   # landmarks for the front plane fit (empty: all visible)
    front_pitch_deg: float = -6.0         # tilt about the lateral axis from the fitted landmark-plane normal
                                          # to the mesh's front (+ = upward); mean of ICT/COMA/meshtalk/LPS
    scale_reference_cm: float = 9.0       # adult mean outer-eye-corner distance (cm), see estimate_scale_cm
    model_dir: str = str(MODEL_DIR)       # folder of the two .tflite files


@dataclass
class FaceLandmarks:
    """468 face landmarks on a mesh and the face's orientation, in the mesh's own frame/units."""

    points: np.ndarray        # (468, 3) float64 on the surface
    visible: np.ndarray       # (468,) bool: the landmark's pixel hit the mesh
    score: float              # detector score of the chosen view, 0..1
    front: np.ndarray         # (3,) unit: direction the face looks
    up: np.ndarray            # (3,) unit: head up, orthogonal to front
    view_scores: list = field(default_factory=list)   # [(view description, score)] per candidate
    timings_ms: dict = field(default_factory=dict)    # {'render': ms, 'detect': ms, 'landmark': ms, ...}
    #: 'landmarks' (the 468-point model placed the face) or 'detector' (the landmark model did not
    #: take the face, e.g. a stylised one: the pose comes from the detector's 6 keypoints, and
    #: ``points`` holds only those, the rest NaN)
    source: str = "landmarks"
    face_flag: float = 1.0    # the landmark model's own face-presence score, 0..1
    keypoints: np.ndarray | None = None  # (6, 3) detector keypoints lifted: eye, eye, nose, mouth, ear, ear

    def as_68(self, lines: bool = False) -> np.ndarray:
        """(68, 3) the Multi-PIE 68 landmarks this result places (:data:`MULTIPIE_68`: the 11 that find
        the pose; with ``lines`` also the lid, lip and nose lines, :data:`MULTIPIE_LINES_68`), NaN elsewhere."""
        out = np.full((68, 3), np.nan)
        if self.source == "landmarks":
            for mp, k in (MULTIPIE_LINES_68 if lines else MULTIPIE_68).items():
                out[k] = self.points[mp]
        return out

    @property
    def evidence(self) -> float:
        """How sure the two models together are that this is a face, 0..1: the detector's score and,
        when the landmark model placed the face, its own face-presence flag as a second, independent
        opinion (1 - (1 - score)(1 - flag)); the detector's score alone otherwise."""
        if self.source != "landmarks":
            return float(self.score)
        return float(1.0 - (1.0 - self.score) * (1.0 - self.face_flag))

    def rotation(self) -> np.ndarray:
        """(3, 3) the rotation taking the mesh's frame to the canonical one (front -> +z, up -> +y)."""
        f = _unit(self.front)
        u = _unit(self.up - (self.up @ f) * f)
        return np.stack([np.cross(u, f), u, f])

    def named(self) -> dict[str, np.ndarray]:
        """{name: (k,3) points} for :data:`NAMED_INDICES` (subject's own left/right); empty for a
        detector-only result."""
        if self.source != "landmarks":
            return {}
        return {k: self.points[list(v)] for k, v in NAMED_INDICES.items()}


# ----------------------------------------------------------------------------- resources

_LOCK = threading.Lock()
_RENDERERS: dict[int, object] = {}
_INTERPRETERS: dict[str, object] = {}


def _renderer(size: int):
    """(pyrender module, the OffscreenRenderer of size x size of the call in progress)."""
    gl_platform()
    import pyrender  # noqa: PLC0415  (lazy: platform must be chosen first)

    r = _RENDERERS.get(size)
    if r is None:
        r = _RENDERERS[size] = pyrender.OffscreenRenderer(size, size)
    return pyrender, r


def _release_renderers() -> None:
    """Free the call's offscreen contexts (one set per call: a context kept across calls would
    outlive whatever else the process does with OpenGL)."""
    while _RENDERERS:
        release_offscreen(_RENDERERS.popitem()[1])


def _interpreter(path: Path):
    """Cached, allocated LiteRT interpreter for a .tflite file; LandmarkModelError if missing/corrupt."""
    key = str(path)
    it = _INTERPRETERS.get(key)
    if it is not None:
        return it
    if not path.is_file():
        raise LandmarkModelError("landmark model file not found (reinstall nfrtool)", path)
    try:
        from ai_edge_litert.interpreter import Interpreter  # noqa: PLC0415
    except ImportError as err:
        raise LandmarkModelError(f"cannot import ai_edge_litert ({err}): pip install ai-edge-litert", path) from None
    try:
        with _quiet_stderr():  # LiteRT prints "INFO: Created TensorFlow Lite XNNPACK delegate" on fd 2
            it = Interpreter(model_path=key, num_threads=1)
            it.allocate_tensors()
    except Exception as err:
        raise LandmarkModelError(f"corrupt or unreadable landmark model ({str(err).splitlines()[0][:200]})",
                                 path) from None
    _INTERPRETERS[key] = it
    return it


class _quiet_stderr:
    """Silence the C library's writes to file descriptor 2 inside the block."""

    def __enter__(self):
        try:
            sys.stderr.flush()
            self.saved = os.dup(2)
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, 2)
            os.close(devnull)
        except OSError:
            self.saved = None
        return self

    def __exit__(self, *exc):
        if self.saved is not None:
            os.dup2(self.saved, 2)
            os.close(self.saved)
        return False


# ----------------------------------------------------------------------------- rendering

@dataclass
class _View:
    """One render: camera pose (4x4), vertical fov (rad), image (H,W) float32, depth (H,W) (0 = miss)."""

    pose: np.ndarray
    yfov: float
    image: np.ndarray
    depth: np.ndarray
    name: str


def _render(V: np.ndarray, F: np.ndarray, direction: np.ndarray, up: np.ndarray, centre: np.ndarray,
            radius: float, p: LandmarkParams, name: str, shading: tuple | None = None) -> _View:
    """Flat grey Lambert render with a headlight from centre + direction (unit, mesh coords);
    ``shading`` = (ambient, gain, gamma): grey = ambient + gain |n.l|^gamma (default (0, albedo, 1))."""
    pr, r = _renderer(p.image_size)
    yfov = math.radians(p.yfov_deg)
    dist = radius * p.frame_margin / math.sin(yfov / 2)
    eye = centre + direction * dist
    pose = look_at(eye, centre, up)
    fn = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-30)
    tri = V[F]
    to_eye = eye[None, :] - tri.mean(axis=1)
    to_eye /= np.maximum(np.linalg.norm(to_eye, axis=1, keepdims=True), 1e-30)
    amb, gain, gamma = (0.0, p.albedo, 1.0) if shading is None else shading
    shade = np.clip(amb + gain * np.abs(np.sum(fn * to_eye, axis=1)) ** gamma, 0.0, 1.0)  # two-sided
    col = np.repeat(shade, 3)[:, None].repeat(3, axis=1)
    prim = pr.Primitive(positions=tri.reshape(-1, 3).astype(np.float32),
                        indices=np.arange(3 * len(F), dtype=np.uint32).reshape(-1, 3),
                        color_0=np.hstack([col, np.ones((len(col), 1))]).astype(np.float32),
                        material=pr.MetallicRoughnessMaterial(baseColorFactor=np.ones(4), doubleSided=True),
                        mode=pr.constants.GLTF.TRIANGLES)
    scene = pr.Scene(bg_color=np.array([p.background] * 3 + [1.0]), ambient_light=np.zeros(3))
    scene.add(pr.Mesh([prim]))
    cam = pr.PerspectiveCamera(yfov=yfov, znear=max(dist - 1.5 * radius, 1e-3 * dist),
                               zfar=dist + 1.5 * radius, aspectRatio=1.0)
    scene.add(cam, pose=pose)
    color, depth = r.render(scene, flags=pr.RenderFlags.FLAT)
    return _View(pose, yfov, color[..., 0].astype(np.float32) / 255.0, np.asarray(depth, np.float32), name)


def _unproject(view: _View, xy: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """Mesh-frame points (N,3) of pixels xy (N,2) (x right, y down, pixel units) at camera depth (N,)."""
    n = view.image.shape[0]
    t = math.tan(view.yfov / 2)
    ndc_x = 2.0 * xy[:, 0] / n - 1.0
    ndc_y = 1.0 - 2.0 * xy[:, 1] / n
    cam = np.stack([ndc_x * t * depth, ndc_y * t * depth, -depth], axis=1)
    return cam @ view.pose[:3, :3].T + view.pose[:3, 3]


# ----------------------------------------------------------------------------- image sampling

def _sample(image: np.ndarray, origin: np.ndarray, ex: np.ndarray, ey: np.ndarray, size: int,
            fill: float) -> np.ndarray:
    """(size,size) bilinear samples of image at origin + (u+.5) ex + (v+.5) ey (pixel units, x/y)."""
    step = max(np.linalg.norm(ex), np.linalg.norm(ey))
    src = ndimage.gaussian_filter(image, sigma=0.5 * step) if step > 1.5 else image
    u = np.arange(size) + 0.5
    px = origin[0] + u[None, :] * ex[0] + u[:, None] * ey[0]
    py = origin[1] + u[None, :] * ex[1] + u[:, None] * ey[1]
    return ndimage.map_coordinates(src, [py - 0.5, px - 0.5], order=1, mode="constant", cval=fill)


def _unrotate(xy: np.ndarray, k: int) -> np.ndarray:
    """Normalised (x,y) in np.rot90(img, k) -> normalised (x,y) in img. xy (...,2)."""
    out = np.array(xy, dtype=np.float64)
    for _ in range(k % 4):
        out = np.stack([1.0 - out[..., 1], out[..., 0]], axis=-1)
    return out


# ----------------------------------------------------------------------------- models

def _anchors(p: LandmarkParams) -> np.ndarray:
    """(896,2) SSD anchor centres (normalised) of BlazeFace short range (MediaPipe ssd_anchors)."""
    out = []
    strides = list(p.anchor_strides)
    i = 0
    while i < len(strides):
        j, repeats = i, 0
        while j < len(strides) and strides[j] == strides[i]:
            j += 1
            repeats += 2
        fm = p.detector_size // strides[i]
        c = (np.arange(fm) + 0.5) / fm
        yy, xx = np.meshgrid(c, c, indexing="ij")
        out.append(np.repeat(np.stack([xx.ravel(), yy.ravel()], 1), repeats, axis=0))
        i = j
    return np.concatenate(out)


@dataclass
class _Detection:
    score: float
    box: np.ndarray        # (4,) xmin, ymin, xmax, ymax normalised
    keypoints: np.ndarray  # (6,2) normalised: eye (image-left when upright), other eye, nose, mouth, 2 tragions


def _detect(img128: np.ndarray, p: LandmarkParams) -> _Detection:
    """Best BlazeFace detection (weighted-averaged with overlapping boxes) of a (128,128) grey image."""
    it = _interpreter(Path(p.model_dir) / DETECTOR_FILE)
    x = np.repeat((img128 * 2.0 - 1.0).astype(np.float32)[None, :, :, None], 3, axis=3)
    it.set_tensor(it.get_input_details()[0]["index"], x)
    it.invoke()
    outs = {d["name"]: it.get_tensor(d["index"]) for d in it.get_output_details()}
    raw = outs["regressors"][0].astype(np.float64)
    logit = np.clip(outs["classificators"][0, :, 0].astype(np.float64), -p.raw_score_clip, p.raw_score_clip)
    score = 1.0 / (1.0 + np.exp(-logit))
    anchors = _anchors(p)
    pts = raw.reshape(-1, 8, 2) / p.detector_size
    centre = pts[:, 0] + anchors
    half = pts[:, 1] / 2
    boxes = np.concatenate([centre - half, centre + half], axis=1)
    kps = pts[:, 2:] + anchors[:, None, :]
    b = int(np.argmax(score))
    bb = boxes[b]
    ix0, iy0 = np.maximum(boxes[:, 0], bb[0]), np.maximum(boxes[:, 1], bb[1])
    ix1, iy1 = np.minimum(boxes[:, 2], bb[2]), np.minimum(boxes[:, 3], bb[3])
    inter = np.clip(ix1 - ix0, 0, None) * np.clip(iy1 - iy0, 0, None)
    area = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
    iou = inter / np.maximum(area + area[b] - inter, 1e-12)
    sel = (iou > p.nms_iou) & (score > 0.5 * score[b])
    w = score[sel] / score[sel].sum()
    return _Detection(float(score[b]), (boxes[sel] * w[:, None]).sum(0), (kps[sel] * w[:, None, None]).sum(0))


def _landmarks_2d(image: np.ndarray, det: _Detection, p: LandmarkParams) -> tuple[np.ndarray, np.ndarray, float]:
    """(468,2) pixel landmarks in image, (468,) model depth (image px, larger = farther) and face score."""
    n = image.shape[0]
    box = det.box * n
    kp = det.keypoints * n
    ex = kp[1] - kp[0]
    ex = ex / max(np.linalg.norm(ex), 1e-9)
    ey = np.array([-ex[1], ex[0]])
    edge = p.roi_scale * max(box[2] - box[0], box[3] - box[1])
    centre = 0.5 * (box[:2] + box[2:])
    step = edge / p.landmark_size
    origin = centre - 0.5 * edge * (ex + ey)
    crop = _sample(image, origin, ex * step, ey * step, p.landmark_size, p.background)
    it = _interpreter(Path(p.model_dir) / LANDMARK_FILE)
    x = np.repeat(crop.astype(np.float32)[None, :, :, None], 3, axis=3)
    it.set_tensor(it.get_input_details()[0]["index"], x)
    it.invoke()
    outs = [it.get_tensor(d["index"]) for d in it.get_output_details()]
    lm = next(o for o in outs if o.size == NUM_LANDMARKS * 3).reshape(NUM_LANDMARKS, 3).astype(np.float64)
    flag = float(1.0 / (1.0 + np.exp(-float(next(o for o in outs if o.size == 1).ravel()[0]))))
    uv = lm[:, :2]
    xy = origin[None, :] + uv[:, :1] * ex[None, :] * step + uv[:, 1:2] * ey[None, :] * step
    return xy, lm[:, 2] * step, flag


# ----------------------------------------------------------------------------- lifting

def _lift(view: _View, xy: np.ndarray, zpx: np.ndarray, surf: Surface, radius: float,
          p: LandmarkParams) -> tuple[np.ndarray, np.ndarray]:
    """(points (N,3) on the surface, visible (N,)) for pixel landmarks xy (N,2), model depth zpx (N,).

    A landmark is visible when its pixel hits the mesh at a depth consistent (within
    ``depth_outlier_ratio`` x face width) with the landmark model's own relative depth
    (rejects pixels seeing through eye/mouth holes); other depths come from the fit
    depth = a + b * zpx over the visible ones.
    """
    d = view.depth
    n = d.shape[0]
    fx, fy = xy[:, 0] - 0.5, xy[:, 1] - 0.5
    x0 = np.clip(np.floor(fx).astype(int), 0, n - 2)
    y0 = np.clip(np.floor(fy).astype(int), 0, n - 2)
    tx, ty = np.clip(fx - x0, 0, 1), np.clip(fy - y0, 0, 1)
    quad = np.stack([d[y0, x0], d[y0, x0 + 1], d[y0 + 1, x0], d[y0 + 1, x0 + 1]], axis=1)
    xn = np.clip(np.round(fx).astype(int), 0, n - 1)
    yn = np.clip(np.round(fy).astype(int), 0, n - 1)
    nearest = d[yn, xn]
    inside = (xy[:, 0] >= 0) & (xy[:, 0] < n) & (xy[:, 1] >= 0) & (xy[:, 1] < n)
    visible = inside & (nearest > 0)
    bil = (quad[:, 0] * (1 - tx) * (1 - ty) + quad[:, 1] * tx * (1 - ty)
           + quad[:, 2] * (1 - tx) * ty + quad[:, 3] * tx * ty)
    smooth = np.all(quad > 0, axis=1) & (np.ptp(quad, axis=1) < p.depth_edge_ratio * radius)
    depth = np.where(smooth, bil, nearest)
    if visible.sum() < 3:
        raise LandmarkError("landmarks missed the mesh")
    # pixel -> mesh units at the face's depth, and the face width in mesh units
    px = 2.0 * math.tan(view.yfov / 2) * float(np.median(depth[visible])) / n
    width = px * float(np.ptp(xy[:, 0]) + np.ptp(xy[:, 1])) / 2
    ok = visible.copy()
    for _ in range(2):
        A = np.stack([np.ones(ok.sum()), zpx[ok]], axis=1)
        coef = np.linalg.lstsq(A, depth[ok], rcond=None)[0] if ok.sum() >= 3 else np.array([np.median(depth[visible]), px])
        pred = coef[0] + coef[1] * zpx
        ok = visible & (np.abs(depth - pred) < p.depth_outlier_ratio * width)
    visible = ok
    depth = np.where(visible, depth, pred)
    return surf.query(_unproject(view, xy, depth), k=p.snap_candidates).point, visible


# ----------------------------------------------------------------------------- orientation

def _unit(v: np.ndarray) -> np.ndarray:
    return v / max(float(np.linalg.norm(v)), 1e-30)


def _orientation(P: np.ndarray, visible: np.ndarray, view: _View, p: LandmarkParams,
                 pitch: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """(front, up) unit vectors from 3D landmarks P (468,3).

    lateral axis (towards the subject's left) = sum of right->left differences of the
    mirror-symmetric landmark pairs :data:`SYMMETRIC_PAIRS` (robust to yaw/roll noise);
    front = normal of the plane fitted through the landmarks, made orthogonal to that axis,
    pointing to the camera, then tipped by ``front_pitch_deg`` about the lateral axis;
    up = front x lateral (checked against mouth -> between the eyes).
    """
    idx = np.array(p.plane_indices if p.plane_indices else np.arange(NUM_LANDMARKS))
    idx = idx[visible[idx]] if visible[idx].sum() >= 3 else idx
    Q = P[idx]
    pairs = np.array(SYMMETRIC_PAIRS)
    lateral = _unit((P[pairs[:, 1]] - P[pairs[:, 0]]).sum(axis=0))
    _, _, vt = np.linalg.svd(Q - Q.mean(0), full_matrices=False)
    front = vt[2] - (vt[2] @ lateral) * lateral
    front = _unit(front)
    # sign: the nose tip protrudes from the eye/mouth-corner plane (true even when the view
    # saw a hollow face mask from behind, where the camera is on the wrong side)
    base = (P[33] + P[263] + P[61] + P[291]) / 4.0
    if front @ (P[4] - base) < 0:
        front = -front
    if pitch and p.front_pitch_deg:
        a = math.radians(p.front_pitch_deg)
        # rotation about the lateral axis: positive tips front towards up
        front = _unit(front * math.cos(a) + np.cross(front, lateral) * math.sin(a))
    up = _unit(np.cross(front, lateral))
    eyes = (P[33] + P[263] + P[133] + P[362]) / 4.0
    mouth = 0.5 * (P[61] + P[291])
    if up @ (eyes - mouth) < 0:  # cannot happen for a proper (non-mirrored) mesh; mirrored input
        up = -up
    return front, up


# ----------------------------------------------------------------------------- main entry

_AXES = [("+x", np.array([1.0, 0, 0])), ("-x", np.array([-1.0, 0, 0])), ("+y", np.array([0, 1.0, 0])),
         ("-y", np.array([0, -1.0, 0])), ("+z", np.array([0, 0, 1.0])), ("-z", np.array([0, 0, -1.0]))]


def _axis_up(direction: np.ndarray) -> np.ndarray:
    """A camera up perpendicular to an axis direction (+y, or +z when looking along y)."""
    return np.array([0, 0, 1.0]) if abs(direction[1]) > 0.5 else np.array([0, 1.0, 0])


def _landmark_view(view: _View, det: _Detection, surf: Surface, radius: float,
                   p: LandmarkParams, t: dict) -> tuple[np.ndarray, np.ndarray, float]:
    """Landmark model on one view + lifting: (points, visible, face-presence flag)."""
    import time  # noqa: PLC0415

    t0 = time.perf_counter()
    xy, zpx, flag = _landmarks_2d(view.image, det, p)
    t1 = time.perf_counter()
    P, vis = _lift(view, xy, zpx, surf, radius, p)
    t["landmark"] = t.get("landmark", 0.0) + 1e3 * (t1 - t0)
    t["lift"] = t.get("lift", 0.0) + 1e3 * (time.perf_counter() - t1)
    return P, vis, flag


def _small(view: _View, p: LandmarkParams) -> np.ndarray:
    """The view's image resampled to the detector's input size."""
    step = p.image_size / p.detector_size
    return _sample(view.image, np.zeros(2), np.array([step, 0.0]), np.array([0.0, step]), p.detector_size,
                   p.background)


def _best_axis_view(V: np.ndarray, F: np.ndarray, centre: np.ndarray, radius: float, p: LandmarkParams,
                    t: dict, view_scores: list) -> tuple[_Detection, _View]:
    """The best detection over the 6 axis views x 4 image turns, and its view (scores appended to
    ``view_scores``, times added to ``t``)."""
    import time  # noqa: PLC0415

    best = None
    ranked = []
    for label, d in _AXES:
        t0 = time.perf_counter()
        view = _render(V, F, d, _axis_up(d), centre, radius, p, label)
        t1 = time.perf_counter()
        small = _small(view, p)
        for k in range(4):
            det = _detect(np.ascontiguousarray(np.rot90(small, k)), p)
            det = _Detection(det.score, det.box, _unrotate(det.keypoints, k))
            # box of the un-rotated image: bounding box of the un-rotated corners
            cx = _unrotate(np.array([[det.box[0], det.box[1]], [det.box[2], det.box[3]]]), k)
            det.box = np.concatenate([cx.min(0), cx.max(0)])
            view_scores.append((f"camera on {label}, image rot {90 * k}", det.score))
            if best is None or det.score > best[0].score:
                best = (det, view)
            if not ranked or ranked[-1][1] != label:
                ranked.append([det.score, label, d])
            ranked[-1][0] = max(ranked[-1][0], det.score)
        t["render"] = t.get("render", 0.0) + 1e3 * (t1 - t0)
        t["detect"] = t.get("detect", 0.0) + 1e3 * (time.perf_counter() - t1)
    return best[0], best[1], sorted(ranked, key=lambda r: -r[0])


def _shading_retry(V: np.ndarray, F: np.ndarray, centre: np.ndarray, radius: float, ranked: list, surf: Surface,
                   p: LandmarkParams, t: dict, view_scores: list):
    """The second pass (``LandmarkParams.retry_*``): the best-scoring camera axes re-rendered upright
    in 4 turns under each retry shading; returns (detection, view, points, visible, flag) of the
    view the landmark model is surest of, or None when none reaches ``min_face_flag``."""
    import time  # noqa: PLC0415

    t0 = time.perf_counter()
    best = None
    for score, label, d in ranked[:p.retry_axes]:
        if score < p.retry_min_score:
            break
        up0 = _axis_up(d)
        for k in range(4):
            up = [up0, np.cross(d, up0), -up0, -np.cross(d, up0)][k]
            for sh in p.retry_shadings:
                view = _render(V, F, d, up, centre, radius, p, f"camera on {label}, turn {90 * k}, shading {sh}",
                               shading=sh)
                det = _detect(_small(view, p), p)
                if det.score < p.retry_min_score:
                    continue
                xy, zpx, flag = _landmarks_2d(view.image, det, p)
                view_scores.append((view.name, det.score))
                if best is None or flag > best[0]:
                    best = (flag, det, view)
    t["retry"] = 1e3 * (time.perf_counter() - t0)
    if best is None or best[0] < p.min_face_flag:
        return None
    flag, det, view = best
    P, vis, flag = _landmark_view(view, det, surf, radius, p, t)
    return det, view, P, vis, flag


def detect_face_landmarks(vertices: np.ndarray, faces: np.ndarray, params: LandmarkParams = LandmarkParams(),
                          name: str = "mesh", whole: tuple | None = None) -> FaceLandmarks:
    """Find the face on a mesh (vertices (V,3) any units/pose, faces (F,3)) and its 468 landmarks.

    ``whole``: the same mesh with every part (vertices, faces; same frame), e.g. with the eyeballs a
    clean-up set aside: when no axis view of the mesh is taken, the second look
    (``LandmarkParams.retry_*``) renders it, since eyes are what a stylised face is read by
    (the sloth dev head: face flag 0.39 at best without its eyeballs, 0.79 with). Landmarks are
    always lifted onto ``vertices``/``faces``.

    Raises :class:`LandmarkError` when a model file is missing/corrupt, or when no view's
    detector score reaches ``params.min_score``.
    """
    V, F = check_arrays(vertices, faces, name)
    W = None if whole is None else check_arrays(whole[0], whole[1], name)
    with _LOCK:
        try:
            return _detect_locked(V, F, params, name, W)
        finally:
            _release_renderers()


def _detect_locked(V: np.ndarray, F: np.ndarray, params: LandmarkParams, name: str,
                   whole: tuple | None = None) -> FaceLandmarks:
    """:func:`detect_face_landmarks` once the mesh is checked, under the module lock."""
    import time  # noqa: PLC0415

    p = params
    t: dict[str, float] = {}
    _interpreter(Path(p.model_dir) / DETECTOR_FILE)
    _interpreter(Path(p.model_dir) / LANDMARK_FILE)
    lo, hi = V.min(0), V.max(0)
    centre = 0.5 * (lo + hi)
    radius = float(np.linalg.norm(V - centre, axis=1).max())
    if radius <= 0:
        raise LandmarkError(f"{name}: degenerate mesh (all vertices coincide)")
    surf = Surface(V, F)
    view_scores: list = []
    det, view, ranked = _best_axis_view(V, F, centre, radius, p, t, view_scores)
    retried = None
    if det.score < p.min_score:
        retried = _shading_retry(*(whole or (V, F)), centre, radius, ranked, surf, p, t, view_scores)
        if retried is None:
            raise LandmarkError(f"no face detected in any view (best detector score {det.score:.2f} "
                                f"< {p.min_score})", name)
        det, view, P, vis, flag = retried
    else:
        P, vis, flag = _landmark_view(view, det, surf, radius, p, t)
    if flag < p.min_face_flag and retried is None:
        retried = _shading_retry(*(whole or (V, F)), centre, radius, ranked, surf, p, t, view_scores)
        if retried is not None:
            det, view, P, vis, flag = retried
    if flag < p.min_face_flag:
        if det.score < p.min_detector_only_score:
            raise LandmarkError(f"no face detected in any view (landmark model face score {flag:.2f} < "
                                f"{p.min_face_flag}, detector {det.score:.2f})", name)
        coarse = _detector_only(view, det, surf, radius, p, flag, view_scores, t)
        # the face seen obliquely from every axis: look at it from where the keypoints say it faces
        view = _render(V, F, coarse.front, coarse.up, centre, radius, p, "keypoint front")
        det2 = _detect(_small(view, p), p)
        view_scores.append(("keypoint front", det2.score))
        if det2.score < p.min_score:
            return coarse
        P, vis, flag = _landmark_view(view, det2, surf, radius, p, t)
        if flag < p.min_face_flag:
            return coarse
        det = det2
    front, up = _orientation(P, vis, view, p)
    score = det.score
    if p.refine:
        t0 = time.perf_counter()
        # re-render along the face's own plane normal (no pitch correction): the landmark
        # model is most accurate looking straight at the face
        nfront, nup = _orientation(P, vis, view, p, pitch=False)
        rview = _render(V, F, nfront, nup, centre, radius, p, "refined front")
        rdet = _detect(_small(rview, p), p)
        t["refine_render_detect"] = 1e3 * (time.perf_counter() - t0)
        view_scores.append(("refined front", rdet.score))
        hollow = front @ (view.pose[:3, 3] - centre) < 0   # best view looked at the mask from behind
        if rdet.score >= (p.min_score if hollow else max(p.min_score, score + p.refine_min_gain)):
            rP, rvis, rflag = _landmark_view(rview, rdet, surf, radius, p, t)
            if rflag >= p.min_face_flag:
                P, vis, score = rP, rvis, rdet.score
                front, up = _orientation(P, vis, rview, p)
    return FaceLandmarks(points=P, visible=vis, score=float(score), front=front, up=up,
                     view_scores=view_scores, timings_ms=t, face_flag=float(flag))


def _detector_only(view: _View, det: _Detection, surf: Surface, radius: float, p: LandmarkParams, flag: float,
                   view_scores: list, t: dict) -> FaceLandmarks:
    """The pose from the detector's 6 keypoints when the landmark model does not take the face
    (stylised heads, faces seen obliquely): front = the normal of the eyes-mouth plane, on the side the
    nose keypoint protrudes to; up = mouth -> between the eyes, orthogonal to front."""
    n = view.image.shape[0]
    xy = det.keypoints * n
    d = view.depth
    xi = np.clip(np.round(xy[:, 0] - 0.5).astype(int), 0, n - 1)
    yi = np.clip(np.round(xy[:, 1] - 0.5).astype(int), 0, n - 1)
    depth = d[yi, xi]
    hit = depth > 0
    if not hit[:4].all():
        raise LandmarkError("no face detected in any view (the detector's eye, nose and mouth keypoints miss "
                            "the mesh)")
    depth = np.where(hit, depth, float(np.median(depth[hit])))
    K = surf.query(_unproject(view, xy, depth), k=p.snap_candidates).point
    eyes = 0.5 * (K[0] + K[1])
    # the face plane through the eyes and the mouth (seen obliquely, the camera direction is not the
    # face's); the nose protrudes from it (also on a hollow mask seen from behind)
    front = _unit(np.cross(K[1] - K[0], K[3] - K[0]))
    if not np.isfinite(front).all() or np.linalg.norm(front) < 0.5:
        front = _unit(view.pose[:3, 2])
    if (K[2] - (K[0] + K[1] + K[3]) / 3.0) @ front < 0:
        front = -front
    up = eyes - K[3]
    up = _unit(up - (up @ front) * front)
    points = np.full((NUM_LANDMARKS, 3), np.nan)
    return FaceLandmarks(points=points, visible=np.zeros(NUM_LANDMARKS, bool), score=float(det.score),
                         front=front, up=up, view_scores=view_scores, timings_ms=t, source="detector",
                         face_flag=float(flag), keypoints=K)
