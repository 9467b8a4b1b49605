"""An independent check of SDF signs on open meshes: voxelise, close small gaps, flood-fill from outside.

The winding-number sign (:mod:`pcgen.sdf.sign`) is trusted on meshes with interiors and small
openings, but on a real CAD mesh nothing says its openings are small. This check shares nothing
with it but the triangles: the surface is rasterised into a voxel grid over [-1.05, 1.05]^3 (dense
surface samples), dilated by ``close_voxels`` so seams and gaps narrower than about twice that are
shut, and the empty voxels connected to the grid's border are outside; everything else is inside.
Samples within the dilated shell (``|sdf|`` below ``(close_voxels + 1.5)`` voxels) are ambiguous
to a voxel method and are not compared. The disagreement is the share of the compared samples
whose signs differ; above ``max_disagreement`` the mesh's sign cannot be trusted.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pcgen.sdf.config import SIGN_CHECK_GRID_HALF as _GRID_HALF
from pcgen.sdf.config import SignCheckConfig  # re-exported: numpy-free, for the command line

__all__ = ["SignCheckConfig", "SignCheck", "voxel_inside", "check_signs"]

@dataclass(frozen=True)
class SignCheck:
    """The outcome of :func:`check_signs` on one mesh."""

    compared: int
    """Samples outside the ambiguous shell, whose signs were compared."""
    disagree: int
    """Of those, how many the two methods put on different sides."""
    disagree_inside: int
    """Of those, how many the SDF calls inside and the flood fill outside."""
    threshold: float

    @property
    def fraction(self) -> float:
        return self.disagree / self.compared if self.compared else 0.0

    @property
    def ok(self) -> bool:
        return self.compared > 0 and self.fraction <= self.threshold

    def reason(self) -> str:
        """One line for a failure record."""
        if self.compared == 0:
            return "sign check: no sample lies outside the voxel shell, nothing to compare"
        return (
            f"sign check: the SDF sign disagrees with a voxel flood fill on {self.disagree} of {self.compared} samples "
            f"({100 * self.fraction:.2f} %, {self.disagree_inside} inside by SDF only; limit {100 * self.threshold:.2f} %)"
        )


def _surface_points(vertices: np.ndarray, faces: np.ndarray, spacing: float) -> np.ndarray:
    """(M, 3) points on every triangle no farther than ``spacing`` apart (barycentric grid per face)."""
    tri = vertices[faces]
    edge = np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2).max(axis=1)
    steps = np.maximum(1, np.ceil(edge / spacing).astype(np.int64))
    out = [vertices]
    for n in np.unique(steps):
        t = tri[steps == n]
        i, j = np.meshgrid(np.arange(n + 1), np.arange(n + 1), indexing="ij")
        keep = (i + j) <= n
        bary = np.stack([i[keep], j[keep]], axis=1) / n  # (K, 2)
        w = np.column_stack([1.0 - bary.sum(axis=1), bary])  # (K, 3)
        out.append(np.einsum("kc,fcd->fkd", w, t).reshape(-1, 3))
    return np.concatenate(out)


def voxel_inside(vertices: np.ndarray, faces: np.ndarray, config: SignCheckConfig = SignCheckConfig()) -> np.ndarray:
    """(R, R, R) bool grid over [-1.05, 1.05]^3: True where not reachable from the border.

    ``vertices`` (V, 3) canonical frame, ``faces`` (F, 3). The (dilated) surface shell counts as
    inside.
    """
    from scipy import ndimage

    r, h = config.resolution, config.voxel
    pts = _surface_points(np.asarray(vertices, np.float64), np.asarray(faces, np.int64), 0.5 * h)
    idx = np.clip(np.floor((pts + _GRID_HALF) / h).astype(np.int64), 0, r - 1)
    shell = np.zeros((r, r, r), dtype=bool)
    shell[idx[:, 0], idx[:, 1], idx[:, 2]] = True
    if config.close_voxels:
        shell = ndimage.binary_dilation(shell, iterations=config.close_voxels)
    labels, _ = ndimage.label(~shell)
    border = np.unique(np.concatenate([labels[[0, -1]].ravel(), labels[:, [0, -1]].ravel(), labels[:, :, [0, -1]].ravel()]))
    outside = np.isin(labels, border[border > 0])
    return ~outside


def check_signs(
    vertices: np.ndarray, faces: np.ndarray, xyz: np.ndarray, sdf: np.ndarray, config: SignCheckConfig = SignCheckConfig()
) -> SignCheck:
    """Compare the signs of ``sdf`` (N,) at ``xyz`` (N, 3) with :func:`voxel_inside` of the mesh."""
    inside = voxel_inside(vertices, faces, config)
    xyz = np.asarray(xyz, np.float64)
    sdf = np.asarray(sdf, np.float64)
    band = (config.close_voxels + 1.5) * config.voxel * np.sqrt(3.0)
    far = np.abs(sdf) > band
    idx = np.clip(np.floor((xyz[far] + _GRID_HALF) / config.voxel).astype(np.int64), 0, config.resolution - 1)
    vox = inside[idx[:, 0], idx[:, 1], idx[:, 2]]
    neg = sdf[far] < 0
    differ = vox != neg
    return SignCheck(
        compared=int(far.sum()), disagree=int(differ.sum()), disagree_inside=int((differ & neg).sum()),
        threshold=config.max_disagreement,
    )
