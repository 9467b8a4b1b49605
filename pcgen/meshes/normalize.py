"""Normalisation of a mesh into the canonical vehicle frame (docs/method.md section 2).

Canonical frame: x forward, y left, z up; origin at the bounding-box centre; uniform scale so the
largest half-extent is 1. The source's axis convention is given as the source axes that point
forward and up (ShapeNetCore.v2: forward ``-z``, up ``+y``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pcgen.meshes.bounds import axis_bounds

__all__ = ["AXES", "AxisConvention", "SHAPENET_AXES", "CANONICAL_AXES", "NormalizedMesh", "axis_rotation", "normalize_mesh"]

AXES = ("+x", "-x", "+y", "-y", "+z", "-z")


@dataclass(frozen=True)
class AxisConvention:
    """Which source axes point to the vehicle's front and to the sky."""

    forward: str = "+x"
    """One of ``+x -x +y -y +z -z``."""
    up: str = "+z"
    """One of ``+x -x +y -y +z -z``, perpendicular to ``forward``."""

    def __post_init__(self) -> None:
        for name, value in (("forward", self.forward), ("up", self.up)):
            if value not in AXES:
                raise ValueError(f"axis {name}={value!r}: expected one of {', '.join(AXES)}")
        if self.forward[1] == self.up[1]:
            raise ValueError(f"forward {self.forward} and up {self.up} must be different axes")


SHAPENET_AXES = AxisConvention(forward="-z", up="+y")
CANONICAL_AXES = AxisConvention(forward="+x", up="+z")


def _axis_vector(axis: str) -> np.ndarray:
    v = np.zeros(3)
    v["xyz".index(axis[1])] = 1.0 if axis[0] == "+" else -1.0
    return v


def axis_rotation(conv: AxisConvention) -> np.ndarray:
    """(3, 3) rotation R with canonical = R @ source."""
    fwd, up = _axis_vector(conv.forward), _axis_vector(conv.up)
    left = np.cross(up, fwd)
    return np.stack([fwd, left, up])


@dataclass(frozen=True)
class NormalizedMesh:
    """A mesh in the canonical frame with what it took to get there."""

    vertices: np.ndarray
    """(V, 3) float64 canonical-frame vertices, inside [-1, 1]^3 with the largest half-extent 1."""
    faces: np.ndarray
    """(F, 3) int64 triangle indices."""
    scale: float
    """Canonical units per source unit."""
    centre: np.ndarray
    """(3,) bounding-box centre in the rotated source frame, source units."""
    metres_per_unit: float
    """Metres per canonical unit."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "_bounds", axis_bounds(self.vertices))  # frozen; derived once

    @property
    def bounds(self) -> np.ndarray:
        """(2, 3) axis-aligned bounding box (min, max)."""
        return self.__dict__["_bounds"]

    @property
    def ground_z(self) -> float:
        """Ground plane height: the lowest vertex (wheel bottoms)."""
        return float(self.__dict__["_bounds"][0, 2])


def normalize_mesh(
    vertices: np.ndarray, faces: np.ndarray, axes: AxisConvention = CANONICAL_AXES, real_length_m: float = 4.5
) -> NormalizedMesh:
    """Rotate, centre and scale ``vertices`` (V, 3) into the canonical frame.

    ``real_length_m`` is the vehicle's real length; ``metres_per_unit = real_length_m / 2`` because
    the length spans [-1, 1] for a vehicle longer than it is wide or tall.
    """
    if real_length_m <= 0:
        raise ValueError(f"real length must be positive, got {real_length_m}")
    v = np.asarray(vertices, dtype=np.float64) @ axis_rotation(axes).T
    lo, hi = axis_bounds(v)
    centre = 0.5 * (lo + hi)
    half = float(np.max(hi - lo)) * 0.5
    if not half > 0:
        raise ValueError("mesh has zero extent")
    scale = 1.0 / half
    out = (v - centre) * scale
    return NormalizedMesh(
        vertices=out,
        faces=np.asarray(faces, dtype=np.int64),
        scale=scale,
        centre=centre,
        metres_per_unit=real_length_m / 2.0,
    )
