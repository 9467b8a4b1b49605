#!/usr/bin/env python3
"""Record the golden sha256 digests of the procedural vehicle meshes for the installed dependencies.

``tests/test_procedural.py::test_golden_mesh_digests`` compares the bytes (vertices + faces)
of a few procedural vehicles with ``tests/golden/procedural_mesh_digests.json``, keyed by the
versions that decide those bytes (manifold3d and numpy, major.minor).  When a dependency
change is intended (a new lock), check the meshes (``pytest tests/test_procedural.py``), then
run ``.venv/bin/python scripts/refresh_mesh_digests.py`` and commit the JSON file: it adds or
replaces the entry of the installed versions and keeps the others.

    .venv/bin/python scripts/refresh_mesh_digests.py          # write the entry
    .venv/bin/python scripts/refresh_mesh_digests.py --check  # exit 1 when it differs
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from importlib.metadata import version
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
GOLDEN = REPO_ROOT / "tests" / "golden" / "procedural_mesh_digests.json"


def digest_key() -> str:
    """The entry of the table that applies here: the versions the mesh bytes depend on."""

    def major_minor(name: str) -> str:
        return ".".join(version(name).split(".")[:2])

    return f"manifold3d {major_minor('manifold3d')}, numpy {major_minor('numpy')}"


def installed_versions() -> str:
    """Full versions of the packages that touch the mesh bytes, for failure messages."""
    import platform

    names = ("manifold3d", "numpy", "trimesh")
    text = ", ".join(f"{n} {version(n)}" for n in names) + f", python {platform.python_version()} on {platform.machine()}"
    found = simd_targets()  # numpy picks its vector math by CPU: one more thing the bytes may depend on
    if found is not None:
        text += f", numpy SIMD targets on this CPU: {', '.join(found) or 'baseline only'}"
    return text


def simd_targets() -> list[str] | None:
    """numpy's optional vector-math targets this CPU runs (e.g. X86_V3, X86_V4, AVX512_ICL); None where
    this numpy does not say."""
    try:
        from numpy._core import _multiarray_umath as umath

        return [t for t in umath.__cpu_dispatch__ if umath.__cpu_features__.get(t)]
    except (ImportError, AttributeError):
        return None


def compute(cases: list[list[int]]) -> dict[str, str]:
    """sha256 of ``vertices.tobytes() + faces.tobytes()`` for every ``[seed, index]`` case."""
    sys.path.insert(0, str(REPO_ROOT))
    from pcgen.meshes.procedural import procedural_vehicle

    out = {}
    for seed, index in cases:
        iid, mesh, _ = procedural_vehicle(index, seed=seed)
        out[iid] = hashlib.sha256(mesh.vertices.tobytes() + mesh.faces.tobytes()).hexdigest()
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="compare only; exit 1 when the entry differs or is missing")
    args = parser.parse_args()
    table = json.loads(GOLDEN.read_text())
    key = digest_key()
    digests = compute(table["cases"])
    if args.check:
        same = table["digests"].get(key) == digests
        print(f"{key}: {'matches' if same else 'DIFFERS from'} {GOLDEN.relative_to(REPO_ROOT)} ({installed_versions()})")
        return 0 if same else 1
    table["digests"][key] = digests
    table["digests"] = dict(sorted(table["digests"].items()))
    text = json.dumps(table, indent=2)
    start, end = text.index('"cases": [') + len('"cases": '), text.index('"digests"')
    text = text[:start] + json.dumps(table["cases"]) + ",\n  " + text[end:]  # the cases on one line
    GOLDEN.write_text(text + "\n")
    print(f"wrote {len(digests)} digests for {key} to {GOLDEN.relative_to(REPO_ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
