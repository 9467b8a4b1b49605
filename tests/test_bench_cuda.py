"""benchmarks/bench_cuda.py (the CUDA check, docs/benchmarks.md): its CPU smoke run passes every part.

The device under test is the CPU here, so every comparison is CPU against CPU (differences 0); what
this guards is that the script runs end to end (data made in code, the four stages' public
functions, the table and the JSON report) and stays ready for a GPU machine.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "benchmarks" / "bench_cuda.py"
PARTS = ("decoder", "fitting", "meshing", "setnet")


@pytest.mark.slow
def test_bench_cuda_cpu_smoke(tmp_path):
    out = tmp_path / "bench_cuda.json"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    env.pop("OUT", None)
    r = subprocess.run([sys.executable, str(SCRIPT), "--device", "cpu", "--size", "tiny", "--out", str(out)],
                       capture_output=True, text=True, timeout=300, cwd=tmp_path, env=env)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    report = json.loads(out.read_text())
    assert report["passed"] is True and report["device"] == "cpu" and report["size"] == "tiny"
    rows = {p["part"]: p for p in report["parts"]}
    assert tuple(rows) == PARTS
    for name, row in rows.items():
        assert row["status"] == "PASS", (name, row["error"], row["agreement"])
        assert row["throughput"] > 0 and row["cpu_throughput"] > 0, name
    # CPU against CPU with the same seeds and data: the same numbers, to the bit.
    assert rows["decoder"]["details"]["cmp_max_rel_loss"] == 0.0
    assert rows["fitting"]["details"]["cmp_max_abs_latent_diff"] == 0.0
    assert rows["meshing"]["details"]["cmp_vertex_chamfer"] == 0.0
    assert rows["setnet"]["details"]["cmp_max_rel_loss"] == 0.0
    assert "| part" in r.stdout and "PASS" in r.stdout
