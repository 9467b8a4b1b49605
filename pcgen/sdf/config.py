"""The configuration of an SDF data set (``pcgen sdf``): :class:`SdfConfig` and its parts, without numpy.

The modules that use them re-export them (:mod:`.sampling`, :mod:`.orient`, :mod:`.sign_check`,
:mod:`.sign`, :mod:`.distance`, :mod:`.samples`); this module is what the command line reads its
defaults from at start-up.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from data_manifests.config_fields import config_to_dict

__all__ = [
    "DISTANCE_BACKENDS", "SIGN_METHODS", "SIGN_CHECK_GRID_HALF", "SamplingConfig", "OrientConfig", "SignCheckConfig",
    "SdfConfig",
]

DISTANCE_BACKENDS = ("igl", "open3d")
"""Names accepted by :func:`pcgen.sdf.distance.unsigned_distance`."""
SIGN_METHODS = ("winding", "parity")
"""Names accepted by :func:`pcgen.sdf.sign.inside_mask`."""
SIGN_CHECK_GRID_HALF = 1.05
"""Half-width of the sign check's voxel grid (:mod:`pcgen.sdf.sign_check`), canonical units: the SDF sampling cube."""


@dataclass(frozen=True)
class SamplingConfig:
    """How the SDF query points of one mesh are drawn."""

    num_samples: int = 250_000
    """Samples per mesh (DeepSDF's reference: about 500k)."""
    near_fraction: float = 0.94
    """Share of samples near the surface (DeepSDF: 47/50); the rest is uniform in the cube."""
    variances: tuple[float, float] = (0.005, 0.0005)
    """Variances of the Gaussian noise on surface points, in DeepSDF's unit-sphere units; half of the near samples each."""
    unit_sphere_buffer: float = 1.03
    """DeepSDF's normalisation buffer: its unit sphere's radius is this times the farthest vertex distance."""
    bound: float = 1.05
    """Half-size of the cube [-bound, bound]^3 (canonical units) holding every sample."""

    def __post_init__(self) -> None:
        if self.num_samples < 1:
            raise ValueError(f"num_samples must be >= 1, got {self.num_samples}")
        if not 0.0 <= self.near_fraction <= 1.0:
            raise ValueError(f"near_fraction must be in [0, 1], got {self.near_fraction}")
        if len(self.variances) != 2 or not all(v > 0 for v in self.variances):
            raise ValueError(f"variances must be two positive numbers, got {self.variances}")
        if not self.bound >= 1.0:
            raise ValueError(f"bound must be >= 1 (the canonical mesh fills [-1, 1]), got {self.bound}")
        if not self.unit_sphere_buffer > 0:
            raise ValueError(f"unit_sphere_buffer must be positive, got {self.unit_sphere_buffer}")
        object.__setattr__(self, "variances", tuple(float(v) for v in self.variances))

    def to_dict(self) -> dict:
        """JSON-ready form (saved in the manifest)."""
        return config_to_dict(self, tuple_fields=("variances",))


@dataclass(frozen=True)
class OrientConfig:
    """How patch orientation is decided."""

    directions: int = 64
    """View directions of the visibility vote (a Fibonacci sphere)."""
    grid: int = 96
    """Rays per side of each direction's square orthographic grid (covers the bounding sphere)."""

    def __post_init__(self) -> None:
        if self.directions < 6 or self.grid < 8:
            raise ValueError(f"need directions >= 6 and grid >= 8, got {self.directions}, {self.grid}")

    def to_dict(self) -> dict:
        return {"directions": self.directions, "grid": self.grid}


@dataclass(frozen=True)
class SignCheckConfig:
    """How the flood-fill check is run and when a mesh fails it."""

    resolution: int = 128
    """Voxels along each axis of [-1.05, 1.05]^3."""
    close_voxels: int = 4
    """Dilation of the surface shell, voxels: closes gaps up to about twice this wide (8 voxels,
    0.13 canonical units at 128: the seams of the ApolloCar3D meshes; 2 leaves 8 of 79 leaking)."""
    max_disagreement: float = 0.01
    """Largest share of compared samples whose signs may differ before the mesh is refused."""

    def __post_init__(self) -> None:
        if self.resolution < 8:
            raise ValueError(f"sign check resolution must be >= 8, got {self.resolution}")
        if self.close_voxels < 0:
            raise ValueError(f"sign check close_voxels must be >= 0, got {self.close_voxels}")
        if not 0.0 <= self.max_disagreement <= 1.0:
            raise ValueError(f"sign check max_disagreement must be in [0, 1], got {self.max_disagreement}")

    @property
    def voxel(self) -> float:
        """Edge length of one voxel, canonical units."""
        return 2.0 * SIGN_CHECK_GRID_HALF / self.resolution

    def to_dict(self) -> dict:
        return {"resolution": self.resolution, "close_voxels": self.close_voxels, "max_disagreement": self.max_disagreement}


@dataclass(frozen=True)
class SdfConfig:
    """Everything that decides the content of an SDF data set."""

    sampling: SamplingConfig = field(default_factory=SamplingConfig)
    """Where the query points are drawn."""
    sign: str = "winding"
    """Sign method: ``winding`` (robust, any mesh) or ``parity`` (watertight meshes only)."""
    distance: str = "igl"
    """Unsigned-distance back end: ``igl`` (exact float64) or ``open3d`` (float32, faster)."""
    orient: OrientConfig = field(default_factory=OrientConfig)
    """Orientation repair before the winding number (``winding`` only)."""
    seed: int = 0
    """Global seed; each instance's samples depend on (seed, instance id) alone."""
    sign_check: SignCheckConfig | None = None
    """Independent flood-fill check of the signs (:mod:`pcgen.sdf.sign_check`); a mesh that fails it
    is recorded as a failure with the reason. None: no check."""

    def __post_init__(self) -> None:
        if self.sign not in SIGN_METHODS:
            raise ValueError(f"sign {self.sign!r}: choose one of {', '.join(SIGN_METHODS)}")
        if self.distance not in DISTANCE_BACKENDS:
            raise ValueError(f"distance {self.distance!r}: choose one of {', '.join(DISTANCE_BACKENDS)}")

    def to_dict(self) -> dict:
        """JSON-ready resolved config, saved in the manifest (its hash guards resume)."""
        d = {"sampling": self.sampling.to_dict(), "sign": self.sign, "distance": self.distance, "seed": self.seed}
        if self.sign == "winding":
            d["orient"] = self.orient.to_dict()
        if self.sign_check is not None:  # absent when off, so earlier manifests keep their hash
            d["sign_check"] = self.sign_check.to_dict()
        return d
