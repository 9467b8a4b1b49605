"""Statistical outlier removal (SOR) of a stacked point cloud, as in docs/method.md section 6.

For each point the mean distance d to its ``k`` nearest other points; a point is an outlier when
``d > mean(d) + std_ratio * std(d)`` (sample standard deviation over all points). This is PCL's
``StatisticalOutlierRemoval(meanK=k, stddevMulThresh=std_ratio)`` and the rule of
``mvdeepsdf.evaluation.metrics.outlier_mask``, which pcgen may not import (it needs no torch and sits below
mvdeepsdf); a test checks that the two agree. ``k`` is capped at N - 1; fewer than 2 points have
no outliers.
"""

from __future__ import annotations

import numpy as np

from pcgen.extract.config import SOR_K, SOR_STD_RATIO  # stated beside ExtractConfig (numpy-free); re-exported

__all__ = ["SOR_K", "SOR_STD_RATIO", "outlier_mask", "outlier_mask_reference", "remove_outliers"]


def _check(points: np.ndarray, k: int) -> tuple[np.ndarray, int]:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got shape {p.shape}")
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    return p, min(k, len(p) - 1)


def _outliers(mean_dist: np.ndarray, std_ratio: float) -> np.ndarray:
    limit = mean_dist.mean() + std_ratio * mean_dist.std(ddof=1)
    return mean_dist > limit


def outlier_mask(points: np.ndarray, k: int = SOR_K, std_ratio: float = SOR_STD_RATIO) -> np.ndarray:
    """(N,) bool, True for the outliers of ``points`` (N, 3) (KD-tree, scipy's cKDTree)."""
    p, k = _check(points, k)
    if len(p) < 2:
        return np.zeros(len(p), dtype=bool)
    from scipy.spatial import cKDTree  # here: importing pcgen.extract (e.g. for the CLI's defaults) stays cheap

    d, _ = cKDTree(p).query(p, k=k + 1)
    return _outliers(d[:, 1:].mean(axis=1), std_ratio)


def outlier_mask_reference(points: np.ndarray, k: int = SOR_K, std_ratio: float = SOR_STD_RATIO) -> np.ndarray:
    """:func:`outlier_mask` by brute force: the full distance matrix, self excluded."""
    p, k = _check(points, k)
    if len(p) < 2:
        return np.zeros(len(p), dtype=bool)
    diff = p[:, None, :] - p[None, :, :]
    dist = np.sqrt(np.einsum("ijk,ijk->ij", diff, diff))
    np.fill_diagonal(dist, np.inf)
    return _outliers(np.sort(dist, axis=1)[:, :k].mean(axis=1), std_ratio)


def remove_outliers(points: np.ndarray, k: int = SOR_K, std_ratio: float = SOR_STD_RATIO) -> np.ndarray:
    """``points`` (N, 3) without the outliers of :func:`outlier_mask`: (M, 3), same dtype and order."""
    p = np.asarray(points)
    return p[~outlier_mask(p, k, std_ratio)]
