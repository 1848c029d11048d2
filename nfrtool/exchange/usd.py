"""USD export (``.usda`` text / ``.usdc`` binary) of a face with UsdSkel blendshapes and animation.

Layout (what Omniverse / Audio2Face, Unreal, Houdini and Apple's tools read)::

    /<Name>            SkelRoot (default prim; stage upAxis and metersPerUnit from the data, see
                       :func:`usd_axes`: a rotation on it only when the input is in neither
                       convention)
      Skel             Skeleton with one joint ``root`` (identity), the mesh rigidly bound to it
        Anim           SkelAnimation: ``blendShapes`` (names) and ``blendShapeWeights``
                       (a default pose, and time samples at the recording's frame rate)
      Face             Mesh: the input's points in its vertex order, vertex normals, ``primvars:st``
                       (face-varying, indexed: the OBJ's UVs as they are), no subdivision
        <shape>        BlendShape per target: ``offsets`` + ``pointIndices`` (only the vertices
                       that move) + ``normalOffsets``
      Looks/face       UsdPreviewSurface material (the OBJ's texture when its .mtl names one)

Needs ``usd-core`` (``pip install 'nfrtool[usd]'``); imported lazily.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from nfrtool.core.errors import MissingComponentError, NfrError, UsageError
from nfrtool.core.fs import atomic_path
from nfrtool.exchange.gltf import check_animation
from nfrtool.exchange.mesh import Mesh

USD_SUFFIXES = (".usda", ".usdc", ".usd")

#: the rotation (3, 3) from glTF's / the canonical axes (up +Y, front +Z) to USD's Z-up convention
#: (up +Z, front -Y: a quarter turn about +X)
Y_UP_TO_Z_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


def usd_axes(axes: np.ndarray | None) -> tuple[str, np.ndarray | None]:
    """(stage upAxis ``"Y"`` or ``"Z"``, the root's rotation (3, 3) or None) for an input whose axes
    ``axes`` (3, 3) takes to up +Y, front +Z (None: it is in them already).

    USD stages are Y-up or Z-up; the vertices stay in the input's coordinates. An input whose up is
    its ±z axis gets ``upAxis = Z`` (and, unless it faces -y, the rotation about that axis which
    turns it to face -y: the Z-up convention); any other gets ``upAxis = Y`` (and, unless it is up +y,
    facing +z, the rotation that makes it so). None: no rotation is needed.
    """
    if axes is None:
        return "Y", None
    R = np.asarray(axes, np.float64)
    up_in = R.T[:, 1]  # the input's up axis, in its coordinates
    if abs(up_in[2]) > 0.5:
        token, rot = "Z", Y_UP_TO_Z_UP @ R
    else:
        token, rot = "Y", R
    return token, None if np.allclose(rot, np.eye(3)) else rot


@dataclass(frozen=True)
class UsdParams:
    """Tunables of the USD export."""

    #: displacements shorter than this share of the mesh's extent count as "does not move"
    still_tol: float = 1e-7
    #: normal changes smaller than this (unit normals) count as none
    normal_tol: float = 1e-5
    base_color: tuple[float, float, float] = (0.80, 0.66, 0.58)
    roughness: float = 0.65


USD = UsdParams()


#: the exact command that installs what USD output needs
USD_INSTALL = "pip install usd-core"


def require_usd(path: str | Path | None = None) -> None:
    """Raise :class:`MissingComponentError` (exit 3) when usd-core (``pxr``) is not installed; imports nothing."""
    import importlib.util

    if importlib.util.find_spec("pxr") is None:
        raise MissingComponentError("USD output needs usd-core", USD_INSTALL, path)


def _pxr():
    require_usd()
    try:
        from pxr import Gf, Sdf, Usd, UsdGeom, UsdShade, UsdSkel, Vt
    except ImportError as exc:  # installed but broken
        raise MissingComponentError(f"USD output needs a working usd-core ({exc})", USD_INSTALL) from None
    return Gf, Sdf, Usd, UsdGeom, UsdShade, UsdSkel, Vt


def _prim_name(name: str) -> str:
    import re

    n = re.sub(r"[^A-Za-z0-9_]", "_", name)
    return n if n and not n[0].isdigit() else f"_{n}"


def write_usd(path: str | Path, mesh: Mesh, deltas: np.ndarray, names: list[str] | tuple[str, ...], *,
              weights: np.ndarray | None = None, animation: np.ndarray | None = None, fps: float = 30.0,
              texture: str | Path | None | bool = True, unit_m: float | None = None,
              axes: np.ndarray | None = None, params: UsdParams = USD) -> Path:
    """Write ``mesh`` (the neutral) with UsdSkel blendshapes, atomically; returns ``path``.

    deltas: (S, V, 3) displacements (mesh units) named ``names``; weights: (S,) default pose;
    animation: (N, S) weights per frame at ``fps`` (time code i = frame i, timeCodesPerSecond = fps);
    texture: True = the image the OBJ's .mtl names, a path, or False/None;
    unit_m: metres per mesh unit (``metersPerUnit``; 0.01 when None — nfrtool's canonical cm);
    axes: (3, 3) rotation taking the input's axes to up +Y, front +Z (None: they are those): the stage's
    ``upAxis`` and the SkelRoot's rotation follow :func:`usd_axes`.
    """
    Gf, Sdf, Usd, UsdGeom, UsdShade, UsdSkel, Vt = _pxr()
    from nfrtool.exchange.gltf import gltf_normals

    path = Path(path)
    if path.suffix.lower() not in USD_SUFFIXES:
        raise UsageError(f"{path}: USD output needs a .usda, .usdc or .usd name")
    v = np.asarray(mesh.vertices, np.float64)
    d = np.asarray(deltas, np.float64)
    S = len(names)
    if d.shape != (S, *v.shape):
        raise ValueError(f"deltas {d.shape} / names {S} do not match vertices {v.shape}")
    prim_names = [_prim_name(n) for n in names]
    if len(set(prim_names)) != S:
        raise ValueError("blendshape names collide once made USD identifiers")
    faces = np.asarray(mesh.faces, np.int64)
    extent = float(np.max(np.ptp(v, axis=0))) if len(v) else 1.0
    n0 = gltf_normals(v, faces)
    root_name = _prim_name(path.stem.split(".")[0]) or "Face"
    with atomic_path(path) as tmp:
        stage = Usd.Stage.CreateNew(str(tmp))
        up_token, rot = usd_axes(axes)
        UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z if up_token == "Z" else UsdGeom.Tokens.y)
        UsdGeom.SetStageMetersPerUnit(stage, float(unit_m) if unit_m else 0.01)
        root = UsdSkel.Root.Define(stage, f"/{root_name}")
        if rot is not None:
            m = np.eye(4)
            m[:3, :3] = rot.T  # Gf matrices act on row vectors
            UsdGeom.Xformable(root.GetPrim()).AddTransformOp().Set(Gf.Matrix4d(m.tolist()))
        stage.SetDefaultPrim(root.GetPrim())
        skel, wattr = _usd_skeleton(stage, root_name, prim_names, weights)
        geo, has_uv = _usd_face_mesh(stage, root_name, mesh, v, faces, n0)
        bind = _usd_bind_skeleton(geo, skel, prim_names)
        targets = _usd_blendshapes(stage, geo, prim_names, (v, d, faces, n0), extent, params)
        bind.CreateBlendShapeTargetsRel().SetTargets(targets)
        _usd_material(stage, root_name, geo, mesh, texture, has_uv, path, params)
        if animation is not None:
            _usd_animation(stage, wattr, animation, S, fps)
        stage.GetRootLayer().Save()
        del stage
    return path


def _usd_skeleton(stage, root_name: str, prim_names: list[str], weights: np.ndarray | None):
    """The one-joint Skeleton and its SkelAnimation (the default pose ``weights``, zeros when None);
    returns (skeleton, the animation's blendShapeWeights attribute)."""
    Gf, Sdf, Usd, UsdGeom, UsdShade, UsdSkel, Vt = _pxr()
    S = len(prim_names)
    skel = UsdSkel.Skeleton.Define(stage, f"/{root_name}/Skel")
    skel.CreateJointsAttr(Vt.TokenArray(["root"]))
    skel.CreateJointNamesAttr(Vt.TokenArray(["root"]))
    eye = Vt.Matrix4dArray([Gf.Matrix4d(1.0)])
    skel.CreateBindTransformsAttr(eye)
    skel.CreateRestTransformsAttr(eye)
    anim = UsdSkel.Animation.Define(stage, f"/{root_name}/Skel/Anim")
    anim.CreateBlendShapesAttr(Vt.TokenArray(prim_names))
    w0 = np.zeros(S) if weights is None else np.asarray(weights, np.float64).reshape(S)
    wattr = anim.CreateBlendShapeWeightsAttr(Vt.FloatArray.FromNumpy(w0.astype(np.float32)))
    UsdSkel.BindingAPI.Apply(skel.GetPrim()).CreateAnimationSourceRel().SetTargets([anim.GetPath()])
    return skel, wattr


def _usd_face_mesh(stage, root_name: str, mesh: Mesh, v: np.ndarray, faces: np.ndarray, n0: np.ndarray):
    """The Face Mesh prim: points, triangles, vertex normals, extent and (when the mesh has them)
    face-varying indexed UVs; returns (the mesh prim, whether it has UVs)."""
    Gf, Sdf, Usd, UsdGeom, UsdShade, UsdSkel, Vt = _pxr()
    geo = UsdGeom.Mesh.Define(stage, f"/{root_name}/Face")
    geo.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(v.astype(np.float32)))
    geo.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(faces), 3, np.int32)))
    geo.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(faces.ravel().astype(np.int32)))
    geo.CreateNormalsAttr(Vt.Vec3fArray.FromNumpy(n0.astype(np.float32)))
    geo.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
    geo.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    geo.CreateExtentAttr(Vt.Vec3fArray([Gf.Vec3f(*map(float, v.min(0))), Gf.Vec3f(*map(float, v.max(0)))]))
    has_uv = mesh.uv is not None and mesh.face_uv is not None
    if has_uv:
        st = UsdGeom.PrimvarsAPI(geo).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray,
                                                     UsdGeom.Tokens.faceVarying)
        st.Set(Vt.Vec2fArray.FromNumpy(np.asarray(mesh.uv, np.float32)))
        st.SetIndices(Vt.IntArray.FromNumpy(np.asarray(mesh.face_uv, np.int32).ravel()))
    return geo, has_uv


def _usd_bind_skeleton(geo, skel, prim_names: list[str]):
    """Bind the mesh rigidly to the skeleton's one joint and name its blend shapes; returns the binding."""
    Gf, Sdf, Usd, UsdGeom, UsdShade, UsdSkel, Vt = _pxr()
    bind = UsdSkel.BindingAPI.Apply(geo.GetPrim())
    bind.CreateSkeletonRel().SetTargets([skel.GetPath()])
    bind.CreateJointIndicesPrimvar(constant=True, elementSize=1).Set(Vt.IntArray([0]))
    bind.CreateJointWeightsPrimvar(constant=True, elementSize=1).Set(Vt.FloatArray([1.0]))
    bind.CreateGeomBindTransformAttr(Gf.Matrix4d(1.0))
    bind.CreateBlendShapesAttr(Vt.TokenArray(prim_names))
    return bind


def _usd_blendshapes(stage, geo, prim_names: list[str], arrays, extent: float, params: UsdParams) -> list:
    """One BlendShape prim per target under the mesh (only the vertices that move or whose normal
    changes); ``arrays`` = (vertices, deltas, faces, neutral normals). Returns their paths."""
    Gf, Sdf, Usd, UsdGeom, UsdShade, UsdSkel, Vt = _pxr()
    from nfrtool.exchange.gltf import gltf_normals

    v, d, faces, n0 = arrays
    targets = []
    for s, pn in enumerate(prim_names):
        bs = UsdSkel.BlendShape.Define(stage, geo.GetPath().AppendChild(pn))
        moved = np.linalg.norm(d[s], axis=1) > params.still_tol * extent
        dn = gltf_normals(v + d[s], faces) - n0 if moved.any() else np.zeros_like(v)
        touched = moved | (np.linalg.norm(dn, axis=1) > params.normal_tol)
        idx = np.flatnonzero(touched)
        if len(idx) == 0:
            idx = np.array([0])  # an empty shape (ARKit's tongueOut): one zero offset
        off = np.where(moved[:, None], d[s], 0.0)[idx]
        bs.CreateOffsetsAttr(Vt.Vec3fArray.FromNumpy(off.astype(np.float32)))
        bs.CreateNormalOffsetsAttr(Vt.Vec3fArray.FromNumpy(dn[idx].astype(np.float32)))
        bs.CreatePointIndicesAttr(Vt.IntArray.FromNumpy(idx.astype(np.int32)))
        targets.append(bs.GetPath())
    return targets


def _usd_material(stage, root_name: str, geo, mesh: Mesh, texture, has_uv: bool, path: Path,
                  params: UsdParams) -> None:
    """The UsdPreviewSurface material (textured when there is a texture and UVs), bound to the mesh."""
    Gf, Sdf, Usd, UsdGeom, UsdShade, UsdSkel, Vt = _pxr()
    from nfrtool.exchange.gltf import find_texture

    mat = UsdShade.Material.Define(stage, f"/{root_name}/Looks/face")
    sh = UsdShade.Shader.Define(stage, f"/{root_name}/Looks/face/surface")
    sh.CreateIdAttr("UsdPreviewSurface")
    sh.CreateInput("roughness", Sdf.ValueTypeNames.Float).Set(float(params.roughness))
    sh.CreateInput("metallic", Sdf.ValueTypeNames.Float).Set(0.0)
    color = sh.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f)
    color.Set(Gf.Vec3f(*params.base_color))
    tex_path = find_texture(mesh) if texture is True else (Path(texture) if texture else None)
    if tex_path is not None and has_uv:
        reader = UsdShade.Shader.Define(stage, f"/{root_name}/Looks/face/st")
        reader.CreateIdAttr("UsdPrimvarReader_float2")
        reader.CreateInput("varname", Sdf.ValueTypeNames.Token).Set("st")
        tex = UsdShade.Shader.Define(stage, f"/{root_name}/Looks/face/diffuse")
        tex.CreateIdAttr("UsdUVTexture")
        rel = os.path.relpath(Path(tex_path).resolve(), path.resolve().parent)
        tex.CreateInput("file", Sdf.ValueTypeNames.Asset).Set(rel.replace(os.sep, "/"))
        tex.CreateInput("st", Sdf.ValueTypeNames.Float2).ConnectToSource(reader.ConnectableAPI(), "result")
        color.ConnectToSource(tex.ConnectableAPI(), "rgb")
    mat.CreateSurfaceOutput().ConnectToSource(sh.ConnectableAPI(), "surface")
    UsdShade.MaterialBindingAPI.Apply(geo.GetPrim()).Bind(mat)


def _usd_animation(stage, wattr, animation: np.ndarray, S: int, fps: float) -> None:
    """The stage's time range at ``fps`` and one blendShapeWeights time sample per frame."""
    Gf, Sdf, Usd, UsdGeom, UsdShade, UsdSkel, Vt = _pxr()
    a = check_animation(animation, S, fps)
    stage.SetTimeCodesPerSecond(float(fps))
    stage.SetFramesPerSecond(float(fps))
    stage.SetStartTimeCode(0)
    stage.SetEndTimeCode(len(a) - 1)
    a32 = a.astype(np.float32)
    for i in range(len(a)):
        wattr.Set(Vt.FloatArray.FromNumpy(a32[i]), Usd.TimeCode(i))


@dataclass
class UsdContents:
    """What :func:`read_usd` returns: points (V, 3); faces (F, 3); names (S,); shapes (S, V, 3)
    = each blendshape evaluated at weight 1 by UsdSkel (deltas from the points); weights (S,)
    the default pose; animation (N, S) or None; fps; uv (V_uv, 2) / face_uv (F, 3) or None;
    meters_per_unit; up_axis; world (4, 4): the mesh's local-to-world transform (column vectors);
    time_range: (startTimeCode, endTimeCode) or None when the stage authors none."""

    points: np.ndarray
    faces: np.ndarray
    names: list[str]
    deltas: np.ndarray
    weights: np.ndarray
    animation: np.ndarray | None
    fps: float
    uv: np.ndarray | None
    face_uv: np.ndarray | None
    meters_per_unit: float
    up_axis: str
    world: np.ndarray = field(default_factory=lambda: np.eye(4))
    time_range: tuple[float, float] | None = None


def read_usd(path: str | Path) -> UsdContents:
    """Read back a file :func:`write_usd` wrote, evaluating each blendshape with UsdSkel."""
    Gf, Sdf, Usd, UsdGeom, UsdShade, UsdSkel, Vt = _pxr()
    stage = Usd.Stage.Open(str(path))
    if stage is None:
        raise NfrError("cannot open as USD", path)
    mesh = next((UsdGeom.Mesh(p) for p in stage.Traverse() if p.IsA(UsdGeom.Mesh)), None)
    if mesh is None:
        raise NfrError("no mesh in the USD file", path)
    pts = np.array(mesh.GetPointsAttr().Get(), np.float64)
    faces = np.array(mesh.GetFaceVertexIndicesAttr().Get(), np.int64).reshape(-1, 3)
    bind = UsdSkel.BindingAPI(mesh.GetPrim())
    names = list(bind.GetBlendShapesAttr().Get() or [])
    query = UsdSkel.BlendShapeQuery(bind)
    offsets = query.ComputeSubShapePointOffsets()
    indices = query.ComputeBlendShapePointIndices()
    deltas = np.zeros((len(names), *pts.shape))
    for s in range(len(names)):
        w = np.zeros(len(names), np.float32)
        w[s] = 1.0
        sub_w, bs_idx, sub_idx = query.ComputeSubShapeWeights(Vt.FloatArray.FromNumpy(w))
        p = Vt.Vec3fArray.FromNumpy(pts.astype(np.float32))
        query.ComputeDeformedPoints(sub_w, bs_idx, sub_idx, indices, offsets, p)
        deltas[s] = np.array(p, np.float64) - pts.astype(np.float32)
    skel = UsdSkel.Skeleton(bind.GetSkeletonRel().GetTargets() and stage.GetPrimAtPath(
        bind.GetSkeletonRel().GetTargets()[0]))
    anim_prim = stage.GetPrimAtPath(UsdSkel.BindingAPI(skel.GetPrim()).GetAnimationSourceRel().GetTargets()[0])
    anim = UsdSkel.Animation(anim_prim)
    wattr = anim.GetBlendShapeWeightsAttr()
    weights = np.array(wattr.Get(Usd.TimeCode.Default()) or np.zeros(len(names)), np.float64)
    times = wattr.GetTimeSamples()
    animation = np.array([np.array(wattr.Get(t), np.float64) for t in times]) if times else None
    st = UsdGeom.PrimvarsAPI(mesh).GetPrimvar("st")
    uv = face_uv = None
    if st and st.HasValue():
        uv = np.array(st.Get(), np.float64)
        face_uv = np.array(st.GetIndices(), np.int64).reshape(-1, 3)
    world = np.array(UsdGeom.Xformable(mesh.GetPrim()).ComputeLocalToWorldTransform(Usd.TimeCode.Default()),
                     np.float64).T  # Gf: row vectors
    layer = stage.GetRootLayer()
    span = ((float(stage.GetStartTimeCode()), float(stage.GetEndTimeCode()))
            if layer.HasStartTimeCode() and layer.HasEndTimeCode() else None)
    return UsdContents(pts, faces, names, deltas, weights, animation, float(stage.GetTimeCodesPerSecond()),
                       uv, face_uv, float(UsdGeom.GetStageMetersPerUnit(stage)), str(UsdGeom.GetStageUpAxis(stage)),
                       world, span)
