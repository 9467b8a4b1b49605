"""``pcgen meshes match``: the CAD model that best fits each real vehicle's labelled box.

For each vehicle of a sweep folder whose source records hold the labelled box size ``size_m`` =
(length, width, height) in metres (``pcgen extract`` writes it), every candidate of a mesh source
(any ``--meshes`` string, e.g. ``$MVDEEPSDF_DATA/cars/apollocar3d?forward=+z&up=-y&units=m``) is
normalised into the canonical frame and scaled as pose replay scales it (``pcgen render --poses``:
one canonical unit = the box's half-length, so its largest half-extent becomes ``length / 2``), and
scored by the sum of squared log ratios of its three dimensions (x, y, z extents) to the box's:

    score = ln(L_m / L_b)^2 + ln(W_m / W_b)^2 + ln(H_m / H_b)^2,   (L_m, W_m, H_m) = extent * L_b / 2

so the score measures the proportions of the mesh as it will be rendered (a model at another
absolute size but the same proportions fits perfectly; ``units`` does not matter). The smallest
score wins; ties go to the first candidate in instance-id order. A model that cannot be loaded is
left out (listed in ``match.json``).

Writes ``OUT/<instance_id>.ply`` (the chosen mesh normalised into the canonical frame, as
``pcgen meshes export`` writes it) and ``OUT/match.json`` (per vehicle: the chosen model's
instance id and source, its sha256, its dimensions at its own scale and as replayed, the box and the
score; the criterion; the tracks folder and its config hash; failures and models left out).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from data_manifests.opener import open_dataset
from data_manifests.storage import Location, write_bytes_atomic
from pcgen.meshes.sources import LoadedMesh, MeshError, load_mesh, resolve_meshes

__all__ = ["MATCH_FILE", "CRITERION", "Candidate", "fit_score", "match_meshes"]

MATCH_FILE = "match.json"
CRITERION = ("smallest sum over length, width and height of ln(mesh / box)^2, the mesh normalised and scaled as pose "
             "replay scales it (largest half-extent = box length / 2)")


@dataclass(frozen=True)
class Candidate:
    """One loaded CAD model and its canonical extent."""

    loaded: LoadedMesh
    extent: np.ndarray
    """(3,) canonical x, y, z extents (largest 2)."""

    @property
    def dimensions_m(self) -> list[float]:
        """Length, width, height at the model's own scale (metres)."""
        return [float(v) for v in self.extent * self.loaded.mesh.metres_per_unit]


def fit_score(extent: np.ndarray, size_m: tuple[float, float, float]) -> tuple[float, np.ndarray]:
    """(score, replayed dimensions in metres) of a canonical ``extent`` against a box ``size_m`` (module docstring)."""
    box = np.asarray(size_m, dtype=np.float64)
    replayed = np.asarray(extent, dtype=np.float64) * box[0] / 2.0
    return float(np.sum(np.log(replayed / box) ** 2)), replayed


def _candidates(meshes: str) -> tuple[list[Candidate], list[dict]]:
    items = resolve_meshes(meshes)
    out, skipped = [], []
    for item in items:
        try:
            loaded = load_mesh(item)
        except MeshError as exc:
            skipped.append({"instance_id": item.instance_id, "source": item.source, "reason": str(exc)})
            continue
        lo, hi = loaded.mesh.bounds
        out.append(Candidate(loaded, hi - lo))
    return out, skipped


def _ply_bytes(loaded: LoadedMesh) -> bytes:
    import trimesh

    mesh = loaded.mesh
    data = trimesh.Trimesh(np.asarray(mesh.vertices), np.asarray(mesh.faces), process=False).export(file_type="ply")
    return data if isinstance(data, bytes) else data.encode()


def match_meshes(tracks: Location, meshes: str, out_dir: str | Path) -> dict:
    """Pick and write the best-fitting model of ``meshes`` for every vehicle of ``tracks`` (module docstring).

    Returns the ``match.json`` content. Raises :class:`MeshError` when ``meshes`` resolves to no
    usable model, :class:`~data_manifests.opener.DatasetError` for a bad tracks folder.
    """
    dataset = open_dataset(tracks, "sweeps")
    candidates, skipped = _candidates(meshes)
    if not candidates:
        raise MeshError(f"--meshes {meshes!r}: no usable model ({len(skipped)} could not be loaded)")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    matches, failures = [], []
    for source in sorted(dataset.manifest.sources, key=lambda s: s["instance_id"]):
        iid = source["instance_id"]
        size = source.get("size_m")
        if not (isinstance(size, (list, tuple)) and len(size) == 3 and all(float(v) > 0 for v in size)):
            failures.append({"instance_id": iid, "source": source.get("source", ""),
                             "reason": f"no labelled box size (size_m) in its source record: {size!r}"})
            continue
        ranked = sorted(((fit_score(c.extent, size), c) for c in candidates), key=lambda sc: sc[0][0])  # stable: ties keep id order
        (score, replayed), best = ranked[0]
        file = f"{iid}.ply"
        write_bytes_atomic(out / file, _ply_bytes(best.loaded))
        matches.append({
            "instance_id": iid,
            "file": file,
            "model": best.loaded.item.instance_id,
            "source": best.loaded.item.source,
            "mesh_sha256": best.loaded.sha256,
            "model_dimensions_m": best.dimensions_m,
            "replayed_dimensions_m": [float(v) for v in replayed],
            "box_size_m": [float(v) for v in size],
            "score": score,
            "runner_up": ({"model": ranked[1][1].loaded.item.instance_id, "score": ranked[1][0][0]}
                          if len(ranked) > 1 else None),
        })
    report = {
        "tracks": {"location": str(dataset.location), "config_hash": dataset.config_hash},
        "meshes": meshes,
        "criterion": CRITERION,
        "candidates": len(candidates),
        "matches": matches,
        "failures": failures,
        "skipped_models": skipped,
    }
    write_bytes_atomic(out / MATCH_FILE, (json.dumps(report, indent=1) + "\n").encode())
    return report
