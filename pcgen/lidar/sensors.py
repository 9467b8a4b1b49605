"""LiDAR sensor models as data: presets shipped as TOML, custom sensors from TOML/JSON/YAML.

A sensor is a set of beams (fixed inclinations, one per ring) swept over ``columns`` evenly spaced
azimuths per revolution. Metric quantities (ranges, noise) are in metres; the renderer converts
them to canonical units with the mesh's metres-per-unit factor.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from pcgen.lidar.learned_drop import FEATURES, LearnedDrop

__all__ = [
    "DropModel",
    "LidarConfig",
    "SensorConfigError",
    "PRESET_NAMES",
    "load_preset",
    "load_sensor_file",
    "resolve_lidar",
    "list_presets",
]


class SensorConfigError(ValueError):
    """A sensor description is malformed; the message names the file and the field."""


@dataclass(frozen=True)
class DropModel:
    """Ray-drop model: parametric rates, optionally times a learned per-ray model.

    A return is kept with probability (1 - base)(1 - grazing)(1 - far) where grazing grows
    quadratically from 0 at ``grazing_start_deg`` to ``grazing_rate`` at 90 deg incidence and far
    grows quadratically from 0 at range 0 to ``far_rate`` at the max range; with ``learned``, times
    that model's keep probability (:mod:`pcgen.lidar.learned_drop`, fitted by ``pcgen fit-sensor``).
    """

    base_rate: float = 0.0
    """Probability that any return is dropped."""
    grazing_start_deg: float = 90.0
    """Incidence angle (between ray and surface normal) above which grazing drop starts."""
    grazing_rate: float = 0.0
    """Drop probability at 90 deg incidence."""
    far_rate: float = 0.0
    """Drop probability at the max range."""
    learned: LearnedDrop | None = None
    """The learned per-ray keep model (``[drop.learned]``), or None."""

    def keep_probability(self, incidence_deg: np.ndarray, range_m: np.ndarray, max_range_m: float) -> np.ndarray:
        """(N,) probability that each return is recorded."""
        span = max(90.0 - self.grazing_start_deg, 1e-6)
        g = np.clip((incidence_deg - self.grazing_start_deg) / span, 0.0, 1.0) ** 2 * self.grazing_rate
        f = np.clip(range_m / max_range_m, 0.0, 1.0) ** 2 * self.far_rate
        return (1.0 - self.base_rate) * (1.0 - g) * (1.0 - f)

    @property
    def is_off(self) -> bool:
        return self.base_rate == 0.0 and self.grazing_rate == 0.0 and self.far_rate == 0.0 and self.learned is None


@dataclass(frozen=True)
class LidarConfig:
    """A spinning LiDAR (or a virtual depth camera) with its noise and drop model."""

    name: str
    """Preset or file name, stored in every sweep row."""
    inclinations_deg: tuple[float, ...]
    """Beam inclinations in degrees, one per ring, ring 0 first (presets: top beam first)."""
    columns: int
    """Azimuth steps per revolution (range-image width)."""
    max_range_m: float
    """Returns beyond this range are not recorded."""
    range_noise_m: float = 0.0
    """Standard deviation of the Gaussian range noise, metres."""
    beam_divergence_mrad: float = 0.0
    """Full divergence angle of one beam, milliradians (the FPA sub-ray cone)."""
    fpa_subrays: int = 1
    """First Peak Averaging sub-rays per beam; 1 is plain raycasting."""
    fpa_gap_m: float = 0.1
    """Sub-ray hits within this gap of the nearest one form the first peak, metres."""
    drop: DropModel = field(default_factory=DropModel)
    """Ray-drop model."""
    kind: str = "lidar"
    """``lidar`` or ``vdc`` (virtual depth camera); informational."""
    description: str = ""
    """One line for ``pcgen lidars``."""

    @property
    def beams(self) -> int:
        return len(self.inclinations_deg)

    @property
    def azimuth_step_deg(self) -> float:
        return 360.0 / self.columns

    def without_noise(self) -> "LidarConfig":
        """The same beams with noise and drop switched off (``--no-noise``)."""
        return dataclasses.replace(self, range_noise_m=0.0, drop=DropModel())

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["inclinations_deg"] = list(self.inclinations_deg)
        if self.drop.learned is None:
            del d["drop"]["learned"]  # sensors without one keep the config hash they always had
        return d

    def config_hash(self) -> str:
        """sha256 (16 hex digits) of the canonical JSON of this config."""
        cached = self.__dict__.get("_hash")
        if cached is not None:
            return cached
        text = json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))
        digest = hashlib.sha256(text.encode()).hexdigest()[:16]
        object.__setattr__(self, "_hash", digest)  # frozen: computed once, never changes
        return digest


_TOP_KEYS = {
    "name", "description", "kind", "columns", "max_range_m", "range_noise_m",
    "beam_divergence_mrad", "fpa_subrays", "fpa_gap_m", "inclinations_deg",
    "inclination_range", "drop",
}
_DROP_KEYS = {f.name for f in dataclasses.fields(DropModel)}
_LEARNED_KEYS = {f.name for f in dataclasses.fields(LearnedDrop)}
_RANGE_KEYS = {"top_deg", "bottom_deg", "beams"}


def _number(src: str, key: str, value: Any, *, lo: float | None = None, hi: float | None = None,
            lo_open: bool = False, integer: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise SensorConfigError(f"{src}: field {key!r}: expected a number, got {value!r}")
    if integer and (not float(value).is_integer()):
        raise SensorConfigError(f"{src}: field {key!r}: expected an integer, got {value!r}")
    if not math.isfinite(value):
        raise SensorConfigError(f"{src}: field {key!r}: must be finite, got {value!r}")
    if lo is not None and (value <= lo if lo_open else value < lo):
        raise SensorConfigError(f"{src}: field {key!r}: must be {'>' if lo_open else '>='} {lo}, got {value!r}")
    if hi is not None and value > hi:
        raise SensorConfigError(f"{src}: field {key!r}: must be <= {hi}, got {value!r}")
    return int(value) if integer else float(value)


def _check_keys(src: str, where: str, data: dict, allowed: set[str]) -> None:
    unknown = sorted(set(data) - allowed)
    if unknown:
        raise SensorConfigError(
            f"{src}: unknown field(s) {unknown} in {where}; allowed: {sorted(allowed)}"
        )


def _learned(src: str, data: Any) -> LearnedDrop | None:
    """``[drop.learned]``: the bias and one weight per feature, all required (a missing weight is an error,
    not a silent 0)."""
    if data is None:
        return None
    if not isinstance(data, dict):
        raise SensorConfigError(f"{src}: field 'drop.learned': expected a table with bias and {', '.join(FEATURES)}")
    _check_keys(src, "[drop.learned]", data, _LEARNED_KEYS)
    missing = [k for k in ("bias", *FEATURES) if k not in data]
    if missing:
        raise SensorConfigError(f"{src}: [drop.learned] is missing {missing}; give the bias and a weight for each of "
                                f"{', '.join(FEATURES)} (0 for a feature not used)")
    return LearnedDrop(**{k: _number(src, f"drop.learned.{k}", data[k]) for k in ("bias", *FEATURES)})


def lidar_from_dict(data: dict[str, Any], src: str = "<dict>", default_name: str = "custom") -> LidarConfig:
    """Build and validate a :class:`LidarConfig` from parsed TOML/JSON/YAML; ``src`` names the file."""
    if not isinstance(data, dict):
        raise SensorConfigError(f"{src}: expected a table/mapping at the top level, got {type(data).__name__}")
    _check_keys(src, "the top level", data, _TOP_KEYS)
    for key in ("columns", "max_range_m"):
        if key not in data:
            raise SensorConfigError(f"{src}: missing required field {key!r}")
    has_list, has_range = "inclinations_deg" in data, "inclination_range" in data
    if has_list == has_range:
        raise SensorConfigError(
            f"{src}: give exactly one of 'inclinations_deg' (a list) or 'inclination_range' "
            "(a table with top_deg, bottom_deg, beams)"
        )
    if has_list:
        raw = data["inclinations_deg"]
        if not isinstance(raw, list) or not raw:
            raise SensorConfigError(f"{src}: field 'inclinations_deg': expected a non-empty list of degrees")
        incl = tuple(
            _number(src, f"inclinations_deg[{i}]", v, lo=-90.0, hi=90.0) for i, v in enumerate(raw)
        )
    else:
        rng = data["inclination_range"]
        if not isinstance(rng, dict):
            raise SensorConfigError(f"{src}: field 'inclination_range': expected a table")
        _check_keys(src, "[inclination_range]", rng, _RANGE_KEYS)
        for key in sorted(_RANGE_KEYS):
            if key not in rng:
                raise SensorConfigError(f"{src}: missing field 'inclination_range.{key}'")
        top = _number(src, "inclination_range.top_deg", rng["top_deg"], lo=-90.0, hi=90.0)
        bottom = _number(src, "inclination_range.bottom_deg", rng["bottom_deg"], lo=-90.0, hi=90.0)
        beams = _number(src, "inclination_range.beams", rng["beams"], lo=1, hi=4096, integer=True)
        if top <= bottom and beams > 1:
            raise SensorConfigError(
                f"{src}: field 'inclination_range': top_deg ({top}) must be above bottom_deg ({bottom})"
            )
        incl = tuple(float(v) for v in np.round(np.linspace(top, bottom, int(beams)), 6))
    if len(set(incl)) != len(incl):
        raise SensorConfigError(f"{src}: field 'inclinations_deg': contains duplicate inclinations")

    drop_data = data.get("drop", {})
    if not isinstance(drop_data, dict):
        raise SensorConfigError(f"{src}: field 'drop': expected a table")
    _check_keys(src, "[drop]", drop_data, _DROP_KEYS)
    drop = DropModel(
        base_rate=_number(src, "drop.base_rate", drop_data.get("base_rate", 0.0), lo=0.0, hi=1.0),
        grazing_start_deg=_number(src, "drop.grazing_start_deg", drop_data.get("grazing_start_deg", 90.0), lo=0.0, hi=90.0),
        grazing_rate=_number(src, "drop.grazing_rate", drop_data.get("grazing_rate", 0.0), lo=0.0, hi=1.0),
        far_rate=_number(src, "drop.far_rate", drop_data.get("far_rate", 0.0), lo=0.0, hi=1.0),
        learned=_learned(src, drop_data.get("learned")),
    )
    kind = data.get("kind", "lidar")
    if kind not in ("lidar", "vdc"):
        raise SensorConfigError(f"{src}: field 'kind': expected 'lidar' or 'vdc', got {kind!r}")
    name = data.get("name", default_name)
    if not isinstance(name, str) or not name:
        raise SensorConfigError(f"{src}: field 'name': expected a non-empty string")
    return LidarConfig(
        name=name,
        inclinations_deg=incl,
        columns=_number(src, "columns", data["columns"], lo=1, hi=100_000, integer=True),
        max_range_m=_number(src, "max_range_m", data["max_range_m"], lo=0.0, lo_open=True),
        range_noise_m=_number(src, "range_noise_m", data.get("range_noise_m", 0.0), lo=0.0, hi=10.0),
        beam_divergence_mrad=_number(src, "beam_divergence_mrad", data.get("beam_divergence_mrad", 0.0), lo=0.0, hi=100.0),
        fpa_subrays=_number(src, "fpa_subrays", data.get("fpa_subrays", 1), lo=1, hi=64, integer=True),
        fpa_gap_m=_number(src, "fpa_gap_m", data.get("fpa_gap_m", 0.1), lo=0.0, lo_open=True),
        drop=drop,
        kind=kind,
        description=str(data.get("description", "")),
    )


PRESET_NAMES = ("waymo", "kitti", "kitti_fitted", "kitti_learned", "vdc")


def load_preset(name: str) -> LidarConfig:
    """One of :data:`PRESET_NAMES`, read from the TOML shipped in ``pcgen/lidar/presets``."""
    if name not in PRESET_NAMES:
        raise SensorConfigError(f"unknown LiDAR preset {name!r}; presets: {', '.join(PRESET_NAMES)} (or a file path)")
    text = resources.files("pcgen.lidar").joinpath("presets", f"{name}.toml").read_text()
    return lidar_from_dict(tomllib.loads(text), src=f"preset {name}", default_name=name)


def load_sensor_file(path: str | Path) -> LidarConfig:
    """A custom sensor from a ``.toml``, ``.json``, ``.yaml`` or ``.yml`` file."""
    path = Path(path)
    if not path.is_file():
        raise SensorConfigError(f"{path}: sensor file not found")
    text = path.read_text()
    suffix = path.suffix.lower()
    try:
        if suffix == ".toml":
            data = tomllib.loads(text)
        elif suffix == ".json":
            data = json.loads(text)
        elif suffix in (".yaml", ".yml"):
            import yaml

            data = yaml.safe_load(text)
        else:
            raise SensorConfigError(f"{path}: unsupported sensor file type {suffix!r}; use .toml, .json or .yaml")
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as exc:
        raise SensorConfigError(f"{path}: cannot parse: {exc}") from exc
    except Exception as exc:  # yaml.YAMLError without importing yaml at module level
        if exc.__class__.__module__.startswith("yaml"):
            raise SensorConfigError(f"{path}: cannot parse YAML: {exc}") from exc
        raise
    return lidar_from_dict(data, src=str(path), default_name=path.stem)


def resolve_lidar(spec: str) -> LidarConfig:
    """A preset name or a path to a sensor file."""
    if spec in PRESET_NAMES:
        return load_preset(spec)
    if Path(spec).suffix.lower() in (".toml", ".json", ".yaml", ".yml"):
        return load_sensor_file(spec)
    raise SensorConfigError(
        f"--lidar {spec!r}: not a preset ({', '.join(PRESET_NAMES)}) nor a .toml/.json/.yaml sensor file"
    )


def list_presets() -> list[LidarConfig]:
    return [load_preset(n) for n in PRESET_NAMES]
