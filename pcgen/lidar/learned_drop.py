"""A learned per-ray drop model: logistic regression on five features of each return.

PCGen (Li et al., "PCGen: Point Cloud Generator for LiDAR Simulation", ICRA 2023) learns the
probability that a real sensor records a return from features of the simulated one; this is the
small version of that idea which ``pcgen fit-sensor`` fits to real sweeps (:mod:`pcgen.fit_sensor`).
The keep probability of a return is::

    keep = sigmoid(bias + sum_k weight_k * feature_k)

multiplied by the parametric keep probability of :class:`pcgen.lidar.DropModel` (the fit sets that
one off, so the learned model stands alone). The features, in :data:`FEATURES` order, of a return of
beam (ring ``i``, column ``j``) at range ``r``, canonical frame:

- ``log_range_m``: ``ln(r * metres_per_unit)``, the range in metres after range noise;
- ``cos_incidence``: ``|cos|`` of the angle between the beam and the surface normal;
- ``inclination_deg``: the beam's inclination, degrees (the sensor's table);
- ``height_fraction``: the return's height in the mesh's box, ``(z - z_min) / (z_max - z_min)``
  (0 at the bottom of the box, 1 at its roof: windows and wheels sit at different heights);
- ``neighbour_fraction``: the share of the 24 other beams of the 5 x 5 neighbourhood (the two beams
  above and below in inclination order, the two columns either side, azimuth wrapping) whose beam
  also returned and is not occluded (:mod:`pcgen.occlusion`; an ordinary render has no occlusion):
  returns at the mesh's silhouette and beside an occluder have fewer.

Every feature is computed from the geometry of the noisy sweep before any return is dropped, so a
return's features, and its keep probability, do not depend on the random draws of the others.
:func:`ray_features` is the vectorised computation (neighbours by binary search over sorted beam
keys); :func:`neighbour_fraction_reference` is the loop it must agree with (tests/test_learned_drop.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["FEATURES", "NEIGHBOURHOOD", "LearnedDrop", "fit_logistic", "ray_features", "neighbour_fraction",
           "neighbour_fraction_reference", "inclination_ranks"]

FEATURES = ("log_range_m", "cos_incidence", "inclination_deg", "height_fraction", "neighbour_fraction")
"""The model's inputs, in order (module docstring); each is a field of :class:`LearnedDrop` and of ``[drop.learned]``."""
NEIGHBOURHOOD = 2
"""Half-size of the neighbourhood square, in beams and columns: 5 x 5, 24 neighbours."""


@dataclass(frozen=True)
class LearnedDrop:
    """The logistic keep model's coefficients: one per feature of :data:`FEATURES`, and the bias."""

    bias: float = 0.0
    log_range_m: float = 0.0
    cos_incidence: float = 0.0
    inclination_deg: float = 0.0
    height_fraction: float = 0.0
    neighbour_fraction: float = 0.0

    @property
    def weights(self) -> np.ndarray:
        """(5,) float64, in :data:`FEATURES` order."""
        return np.array([getattr(self, f) for f in FEATURES], np.float64)

    def keep_probability(self, features: np.ndarray) -> np.ndarray:
        """(N,) probability that each return is recorded, from ``features`` (N, 5) of :func:`ray_features`."""
        z = self.bias + np.asarray(features, np.float64) @ self.weights
        return 0.5 * (1.0 + np.tanh(0.5 * z))  # sigmoid without overflow

    @staticmethod
    def from_weights(bias: float, weights) -> "LearnedDrop":
        w = [float(v) for v in weights]
        if len(w) != len(FEATURES) or not all(math.isfinite(v) for v in [bias, *w]):
            raise ValueError(f"a learned drop needs {len(FEATURES)} finite weights and a finite bias, got {bias}, {w}")
        return LearnedDrop(float(bias), *w)


def inclination_ranks(inclinations_deg) -> np.ndarray:
    """(B,) int64: each ring's place in the beams sorted by inclination (ties by ring)."""
    incl = np.asarray(inclinations_deg, np.float64)
    rank = np.empty(len(incl), np.int64)
    rank[np.argsort(incl, kind="stable")] = np.arange(len(incl))
    return rank


def neighbour_fraction(rank: np.ndarray, column: np.ndarray, visible: np.ndarray, columns: int) -> np.ndarray:
    """(N,) float64: for every return (beam place ``rank`` (N,) in inclination order, ``column`` (N,)), the
    share of the 24 beams around it (ranks +-2, columns +-2 modulo ``columns``) that hold a return with
    ``visible`` (N,) true. Beams past the top or bottom ring count as empty."""
    rank = np.asarray(rank, np.int64)
    column = np.asarray(column, np.int64)
    n = len(rank)
    if n == 0:
        return np.zeros(0)
    keys = np.sort(rank[visible] * columns + column[visible])
    if len(keys) == 0:  # every return hidden: no beam has a visible neighbour
        return np.zeros(n)
    count = np.zeros(n, np.int64)
    span = range(-NEIGHBOURHOOD, NEIGHBOURHOOD + 1)
    for dr in span:
        r = rank + dr
        for dc in span:
            if dr == 0 and dc == 0:
                continue
            q = r * columns + (column + dc) % columns
            at = np.searchsorted(keys, q)
            found = (at < len(keys)) & (keys[np.minimum(at, len(keys) - 1)] == q) & (r >= 0)
            count += found
    side = 2 * NEIGHBOURHOOD + 1
    return count / float(side * side - 1)


def neighbour_fraction_reference(rank, column, visible, columns: int, beams: int) -> np.ndarray:
    """:func:`neighbour_fraction` written out with a set and loops (slow; for tests)."""
    held = {(int(r), int(c)) for r, c, v in zip(rank, column, visible) if v}
    out = []
    for r, c in zip(rank, column):
        k = 0
        for dr in range(-NEIGHBOURHOOD, NEIGHBOURHOOD + 1):
            for dc in range(-NEIGHBOURHOOD, NEIGHBOURHOOD + 1):
                rr = int(r) + dr
                if (dr or dc) and 0 <= rr < beams and (rr, (int(c) + dc) % columns) in held:
                    k += 1
        out.append(k / 24.0)
    return np.asarray(out, np.float64)


def ray_features(ring: np.ndarray, column: np.ndarray, columns: int, inclinations_deg,
                 range_m: np.ndarray, cos_incidence: np.ndarray, z: np.ndarray, z_bounds: tuple[float, float],
                 visible: np.ndarray) -> np.ndarray:
    """(N, 5) float64 features of N returns in :data:`FEATURES` order.

    ``ring`` (N,) index into ``inclinations_deg`` (the neighbours are taken in inclination order,
    :func:`inclination_ranks`); ``column`` (N,) of ``columns``; ``range_m`` (N,) metres
    (after noise); ``cos_incidence`` (N,); ``z`` (N,) heights, canonical units; ``z_bounds`` the mesh
    box's lowest and highest z, canonical units; ``visible`` (N,) bool: not occluded.
    """
    lo, hi = float(z_bounds[0]), float(z_bounds[1])
    height = (np.asarray(z, np.float64) - lo) / max(hi - lo, 1e-12)
    ring = np.asarray(ring, np.int64)
    incl = np.asarray(inclinations_deg, np.float64)[ring]
    rank = inclination_ranks(inclinations_deg)[ring]
    with np.errstate(divide="ignore"):
        log_range = np.log(np.maximum(np.asarray(range_m, np.float64), 1e-6))
    return np.stack([log_range, np.asarray(cos_incidence, np.float64), incl, height,
                     neighbour_fraction(rank, column, np.asarray(visible, bool), columns)], axis=1)


def fit_logistic(features: np.ndarray, labels: np.ndarray, l2: float = 1e-4, iterations: int = 50) -> LearnedDrop:
    """The :class:`LearnedDrop` that maximises the log-likelihood of ``labels`` (N,) bool given ``features``
    (N, 5), with an L2 penalty ``l2`` (per sample, on the standardised weights, not on the bias).

    Newton's method on standardised features (exact and deterministic; it converges in a few steps for
    five features), then the coefficients are mapped back to the raw features. A feature that does not
    vary gets weight 0; labels of one class give the constant model of their rate (clipped to 1e-4 .. 1 - 1e-4).
    """
    x = np.asarray(features, np.float64)
    y = np.asarray(labels, np.float64)
    if x.ndim != 2 or x.shape[1] != len(FEATURES) or len(x) != len(y) or len(y) == 0:
        raise ValueError(f"features {x.shape} and labels {y.shape}: expected (N, {len(FEATURES)}) and (N,), N > 0")
    mu, sd = x.mean(axis=0), x.std(axis=0)
    varies = sd > 1e-12
    z = np.zeros_like(x)
    z[:, varies] = (x[:, varies] - mu[varies]) / sd[varies]
    a = np.concatenate([np.ones((len(z), 1)), z], axis=1)
    mean = float(np.clip(y.mean(), 1e-4, 1 - 1e-4))
    if y.min() == y.max():  # one class only: the constant model of the (clipped) rate
        return LearnedDrop.from_weights(math.log(mean / (1.0 - mean)), np.zeros(len(FEATURES)))
    # the bias gets a tiny penalty too, so that Newton's steps stay finite however well the features separate
    penalty = np.diag(np.concatenate([[1e-9 * len(y)], np.where(varies, l2 * len(y), 1.0)]))  # 1.0 pins constant columns at 0
    w = np.zeros(len(FEATURES) + 1)
    w[0] = math.log(mean / (1.0 - mean))
    for _ in range(iterations):
        p = 0.5 * (1.0 + np.tanh(0.5 * (a @ w)))
        gradient = a.T @ (y - p) - penalty @ w
        hessian = (a * (p * (1.0 - p))[:, None]).T @ a + penalty
        step = np.linalg.solve(hessian, gradient)
        w += step
        if np.max(np.abs(step)) < 1e-10:
            break
    weights = np.where(varies, w[1:] / np.where(varies, sd, 1.0), 0.0)
    bias = w[0] - float(np.sum(np.where(varies, w[1:] * mu / np.where(varies, sd, 1.0), 0.0)))
    return LearnedDrop.from_weights(bias, weights)
