"""The face's axes in the user's mesh: :class:`Pose` ``(front, up)``, parsed and checked once.

``front`` is the axis the face looks along, ``up`` the axis its top points to ('+x', '-z', ...; a
bare 'x' means '+x'; either may be None: found by standardization). One :class:`Pose` travels from the
command line (or the library's entry points, :meth:`Pose.of`) down to the pose search; the axes are
parsed, and checked to be different, in its constructor only.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nfrtool.core.errors import UsageError

__all__ = ["CUBE_ROTATIONS", "Pose", "SAME_AXES", "axes_rotation", "parse_axis"]

#: the one error for equal (or opposite) front and up axes (the CLI names the flags)
SAME_AXES = "up and front must be different axes"


def _cube_rotations() -> list[np.ndarray]:
    out = []
    for perm in ((0, 1, 2), (0, 2, 1), (1, 0, 2), (1, 2, 0), (2, 0, 1), (2, 1, 0)):
        for sx in (1, -1):
            for sy in (1, -1):
                for sz in (1, -1):
                    R = np.zeros((3, 3))
                    R[0, perm[0]], R[1, perm[1]], R[2, perm[2]] = sx, sy, sz
                    if np.linalg.det(R) > 0:
                        out.append(R)
    return out


#: the 24 proper axis rotations
CUBE_ROTATIONS = _cube_rotations()


def parse_axis(spec: str | None) -> np.ndarray | None:
    """'+y', '-z', 'x' ... -> unit vector, or None."""
    if spec is None or spec == "":
        return None
    s = spec.strip().lower()
    sign = -1.0 if s.startswith("-") else 1.0
    s = s.lstrip("+-")
    if s not in ("x", "y", "z"):
        raise UsageError(f"axis {spec!r} must be one of +x -x +y -y +z -z")
    a = np.zeros(3)
    a["xyz".index(s)] = sign
    return a


def _axis_text(spec: str | None) -> str | None:
    """The canonical spelling ('+x', '-z') of an axis, None for none (raises for a bad one)."""
    a = parse_axis(spec)
    if a is None:
        return None
    k = int(np.argmax(np.abs(a)))
    return ("+" if a[k] > 0 else "-") + "xyz"[k]


@dataclass(frozen=True)
class Pose:
    """The face's axes in the input mesh: ``front`` (it looks along) and ``up`` ('+x', '-z', ... or
    None: found by standardization), validated on construction (known axes, different from each other)
    and kept in their canonical spelling."""

    front: str | None = None
    up: str | None = None

    def __post_init__(self):
        front, up = _axis_text(self.front), _axis_text(self.up)
        object.__setattr__(self, "front", front)
        object.__setattr__(self, "up", up)
        if front is not None and up is not None and front[1] == up[1]:
            raise UsageError(SAME_AXES)

    @classmethod
    def of(cls, pose: Pose | None = None, *, front: str | None = None, up: str | None = None) -> Pose:
        """``pose`` when given (then ``front``/``up`` must be None), else ``Pose(front, up)``."""
        if pose is None:
            return cls(front, up)
        if not isinstance(pose, Pose):
            raise TypeError(f"pose must be a Pose, not {type(pose).__name__}")
        if front is not None or up is not None:
            raise UsageError("give the pose or the front/up axes, not both")
        return pose

    @property
    def front_vector(self) -> np.ndarray | None:
        """The front axis as a unit vector (3,), or None."""
        return parse_axis(self.front)

    @property
    def up_vector(self) -> np.ndarray | None:
        """The up axis as a unit vector (3,), or None."""
        return parse_axis(self.up)

    @property
    def fixed(self) -> bool:
        """Whether any axis is given (standardization then does not search for it)."""
        return self.front is not None or self.up is not None

    def rotations(self) -> list[np.ndarray]:
        """The axis rotations (3, 3) taking ``front`` to +z and ``up`` to +y (all 24 when neither is given)."""
        f, u = self.front_vector, self.up_vector
        return [R for R in CUBE_ROTATIONS
                if (u is None or np.allclose(R @ u, [0, 1, 0])) and (f is None or np.allclose(R @ f, [0, 0, 1]))]

    def rotation(self) -> np.ndarray:
        """The first axis rotation (3, 3) taking ``front`` to +z and ``up`` to +y."""
        return self.rotations()[0]

    def options(self) -> dict:
        """``{"front": ..., "up": ...}``: the keyword form (cache keys, reports)."""
        return {"front": self.front, "up": self.up}


def axes_rotation(front: str | None = None, up: str | None = None) -> np.ndarray:
    """The axis rotation (3, 3) taking the input's ``front`` axis to +z and ``up`` to +y
    ('+x', '-z', ...; either may be None: the first matching axis rotation is taken)."""
    return Pose(front, up).rotation()
