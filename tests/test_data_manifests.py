"""Tests of the data contract: shards, manifest, recovery, validation and dataset definitions."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest
from conftest import make_sweep_table

import data_manifests
from data_manifests import (
    KIND_KEY,
    MANIFEST_NAME,
    SWEEP_SCHEMA,
    SWEEPS,
    VERSION_KEY,
    DatasetDefinition,
    DatasetDefinitionError,
    Manifest,
    ManifestError,
    ShardInfo,
    ShardWriter,
    assign_split,
    config_hash,
    list_dataset_definitions,
    load_dataset_definition,
    next_shard_index,
    recover_shards,
    sha256_file,
    validate_dataset,
)

IDS = ("car-a", "car-b", "car-c")
EXPECT = {"sweeps_per_instance": 6, "range": [3.0, 15.0], "height": [0.8, 1.2], "one_side": True, "points_bound": 1.05}


# -- helpers --------------------------------------------------------------------------------------
def groups_of(table: pa.Table) -> list[pa.Table]:
    """Split a table into per-instance groups, in order of first appearance."""
    col = table.column("instance_id")
    return [table.filter(pc.equal(col, iid)) for iid in dict.fromkeys(col.to_pylist())]


def mutate(table: pa.Table, fn) -> pa.Table:
    """Apply ``fn(rows)`` to the table as a list of row dicts and rebuild it."""
    rows = table.to_pylist()
    fn(rows)
    return pa.Table.from_pylist(rows, schema=SWEEP_SCHEMA)


def source_of(iid: str) -> dict:
    return {
        "instance_id": iid,
        "source": f"procedural:{iid}",
        "mesh_sha256": hashlib.sha256(iid.encode()).hexdigest(),
        "metres_per_unit": 2.25,
        "split": "train",
    }


def build_dataset(
    out_dir: Path,
    table: pa.Table | None = None,
    *,
    ids=IDS,
    status: str = "complete",
    expectations: dict | None = None,
    max_rows: int = 6,
    failures: list | None = None,
) -> Manifest:
    """Write a sweeps dataset (one group per instance, one shard per group by default) + manifest."""
    table = make_sweep_table(ids) if table is None else table
    manifest = Manifest.for_kind(
        SWEEPS,
        created_by="tests",
        config={"dataset": "unit", "ids": list(ids)},
        expectations=dict(EXPECT if expectations is None else expectations),
        sources=[source_of(i) for i in ids],
        failures=list(failures or []),
    )
    with ShardWriter(out_dir, SWEEPS, max_rows=max_rows, on_close=manifest.shards.append) as w:
        for g in groups_of(table):
            w.write(g)
    manifest.status = status
    manifest.totals = {"instances": len(ids), "sweeps": table.num_rows, "seconds": 0.5}
    manifest.write(out_dir / MANIFEST_NAME)
    return manifest


def add_raw_shard(out_dir: Path, name: str, table: pa.Table) -> None:
    """Write ``table`` as-is to ``name`` and list it (with a matching hash) in the manifest."""
    pq.write_table(table, out_dir / name)
    m = Manifest.load(out_dir)
    keys = list(dict.fromkeys(table.column("instance_id").to_pylist())) if "instance_id" in table.column_names else []
    m.shards.append(
        ShardInfo(
            path=name,
            rows=table.num_rows,
            bytes=(out_dir / name).stat().st_size,
            sha256=sha256_file(out_dir / name),
            schema_version=SWEEPS.version,
            keys=keys,
        )
    )
    m.write(out_dir)


def first_shard(out_dir: Path) -> Path:
    return out_dir / Manifest.load(out_dir).shards[0].path


def checks(report, severity="error") -> set[str]:
    return report.checks_failed(severity)


# -- shards ---------------------------------------------------------------------------------------
def test_write_read_round_trip(tmp_path):
    table = make_sweep_table(IDS)
    infos: list[ShardInfo] = []
    with ShardWriter(tmp_path, SWEEPS, on_close=infos.append) as w:
        for g in groups_of(table):
            w.write(g)
    assert [i.path for i in infos] == ["sweeps-00000.parquet"]
    info = infos[0]
    path = tmp_path / info.path
    assert info.rows == 18 and info.keys == list(IDS)
    assert info.bytes == path.stat().st_size
    assert info.sha256 == sha256_file(path)
    assert info.schema_version == SWEEPS.version
    back = pq.read_table(path)
    assert back.schema.metadata[KIND_KEY] == b"sweeps"
    assert back.schema.metadata[VERSION_KEY] == SWEEPS.version.encode()
    assert pq.read_metadata(path).metadata[KIND_KEY] == b"sweeps"
    assert back.replace_schema_metadata(None).equals(table)
    assert back.schema.remove_metadata().equals(SWEEP_SCHEMA)
    assert sorted(os.listdir(tmp_path)) == ["sweeps-00000.parquet"]  # no temporary left


def test_prefix_start_index_and_row_dicts(tmp_path):
    table = make_sweep_table(["x"], sweeps=2, points=3)
    with ShardWriter(tmp_path, SWEEPS, prefix="part", start_index=7, max_rows=1) as w:
        w.write(table.to_pylist())  # rows as dicts
        w.write({n: table.column(n).to_pylist() for n in table.column_names})  # columns as a mapping
    assert [s.path for s in w.shards] == ["part-00007.parquet", "part-00008.parquet"]
    assert w.next_index == 9
    assert pq.read_table(tmp_path / "part-00008.parquet").replace_schema_metadata(None).equals(table)


def test_rollover_on_rows_only_between_groups(tmp_path):
    table = make_sweep_table([f"v{i}" for i in range(5)])  # 5 groups of 6 rows
    with ShardWriter(tmp_path, SWEEPS, max_rows=10) as w:
        for g in groups_of(table):
            w.write(g)
    assert [s.rows for s in w.shards] == [12, 12, 6]
    assert [s.keys for s in w.shards] == [["v0", "v1"], ["v2", "v3"], ["v4"]]
    assert sorted(os.listdir(tmp_path)) == [f"sweeps-0000{i}.parquet" for i in range(3)]


def test_rollover_on_bytes_only_between_groups(tmp_path):
    table = make_sweep_table([f"v{i}" for i in range(4)])
    groups = groups_of(table)
    one = groups[0].nbytes
    with ShardWriter(tmp_path / "a", SWEEPS, max_bytes=one + 1) as w:
        for g in groups:
            w.write(g)
    assert [s.rows for s in w.shards] == [12, 12]  # a group never splits; close after the second
    with ShardWriter(tmp_path / "b", SWEEPS, max_bytes=1) as w:
        for g in groups:
            w.write(g)
    assert [s.rows for s in w.shards] == [6, 6, 6, 6]


def test_same_input_same_bytes(tmp_path):
    table = make_sweep_table([f"v{i}" for i in range(4)])
    shas = []
    for sub in ("a", "b"):
        with ShardWriter(tmp_path / sub, SWEEPS, max_rows=12) as w:
            for g in groups_of(table):
                w.write(g)
        shas.append([(s.path, s.sha256) for s in w.shards])
    assert shas[0] == shas[1]
    for name, _ in shas[0]:
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()


def test_exception_in_with_block_writes_nothing(tmp_path):
    table = make_sweep_table(["a", "b"])
    with pytest.raises(RuntimeError, match="boom"):
        with ShardWriter(tmp_path, SWEEPS) as w:
            w.write(table)
            raise RuntimeError("boom")
    assert os.listdir(tmp_path) == []


def test_exception_keeps_closed_shards_only(tmp_path):
    table = make_sweep_table(["a", "b"])
    with pytest.raises(RuntimeError):
        with ShardWriter(tmp_path, SWEEPS, max_rows=6) as w:
            w.write(groups_of(table)[0])  # closes shard 0
            w.write(groups_of(table)[1].slice(0, 3))  # buffered: 3 rows
            raise RuntimeError("boom")
    assert sorted(os.listdir(tmp_path)) == ["sweeps-00000.parquet"]


def test_write_rejects_bad_columns(tmp_path):
    table = make_sweep_table(["a"], sweeps=2, points=4)
    with ShardWriter(tmp_path, SWEEPS) as w:
        with pytest.raises(ValueError, match="'range'"):
            w.write(table.drop_columns(["range"]))
        bad = table.set_column(table.schema.get_field_index("range"), "range", pa.array(["far"] * 2))
        with pytest.raises(ValueError, match="'range'"):
            w.write(bad)
        with pytest.raises(ValueError, match="'extra'"):
            w.write(table.append_column("extra", pa.array([1, 2])))
        nulls = table.set_column(table.schema.get_field_index("lidar"), "lidar", pa.array([None, "waymo"]))
        with pytest.raises(ValueError, match="'lidar'.*null"):
            w.write(nulls)
        fractional = table.set_column(table.schema.get_field_index("sweep_index"), "sweep_index", pa.array([0.5, 1.0]))
        with pytest.raises(ValueError, match="'sweep_index'"):
            w.write(fractional)
        # a numeric column of a wider type is cast
        wide = table.set_column(
            table.schema.get_field_index("range"), "range", table.column("range").cast(pa.float64())
        )
        w.write(wide)
    back = pq.read_table(tmp_path / w.shards[0].path)
    assert back.schema.field("range").type == pa.float32()
    assert w.shards[0].rows == 2


def test_shards_readable_by_pandas_polars_duckdb(tmp_path):
    duckdb = pytest.importorskip("duckdb")
    pd = pytest.importorskip("pandas")
    pl = pytest.importorskip("polars")
    table = make_sweep_table([f"v{i}" for i in range(4)])
    with ShardWriter(tmp_path, SWEEPS, max_rows=12) as w:
        for g in groups_of(table):
            w.write(g)
    assert len(w.shards) == 2
    pattern = str(tmp_path / "*.parquet")
    assert duckdb.sql(f"select count(*) from '{pattern}'").fetchall()[0][0] == 24
    assert duckdb.sql(f"select sum(len(points)) from '{pattern}'").fetchall()[0][0] == 24 * 50
    df = pd.concat([pd.read_parquet(tmp_path / s.path) for s in w.shards])
    assert len(df) == 24 and list(df.columns) == SWEEP_SCHEMA.names
    pl_df = pl.read_parquet(pattern)
    assert pl_df.height == 24
    assert pl_df["instance_id"].unique().sort().to_list() == ["v0", "v1", "v2", "v3"]


# -- manifest -------------------------------------------------------------------------------------
def test_config_hash_is_canonical():
    assert config_hash({"b": 1, "a": [1, 2.5]}) == config_hash({"a": [1, 2.5], "b": 1})
    assert config_hash({"b": 1, "a": 2}) == hashlib.sha256(b'{"a":2,"b":1}').hexdigest()


def test_manifest_schema_is_shipped_as_package_data():
    schema = data_manifests.manifest_schema()
    assert schema["$schema"] == "https://json-schema.org/draft/2020-12/schema"
    assert "shards" in schema["required"]


def test_manifest_round_trip(tmp_path):
    m = build_dataset(tmp_path)
    loaded = Manifest.load(tmp_path / MANIFEST_NAME)
    assert loaded == m
    assert Manifest.load(tmp_path) == m  # a directory works too
    assert loaded.config_hash == config_hash(m.config)
    assert isinstance(loaded.shards[0], ShardInfo)
    assert loaded.shard_keys() == list(IDS)
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []


def _corrupt_manifest(tmp_path, edit):
    build_dataset(tmp_path)
    p = tmp_path / MANIFEST_NAME
    data = json.loads(p.read_text())
    edit(data)
    p.write_text(json.dumps(data))
    return p


@pytest.mark.parametrize(
    "edit, field",
    [
        (lambda d: d.pop("status"), "status"),
        (lambda d: d.update(status="done"), "status"),
        (lambda d: d.update(config="x"), "config"),
        (lambda d: d["shards"][0].update(rows="6"), "shards[0].rows"),
        (lambda d: d["shards"][0].pop("sha256"), "shards[0].sha256"),
        (lambda d: d["sources"][1].update(instance_id=3), "sources[1].instance_id"),
        (lambda d: d["expectations"].update(range=[3.0]), "expectations.range"),
        (lambda d: d.update(colour="red"), "colour"),
        (lambda d: d.update(manifest_version="2.0"), "manifest_version"),
        (lambda d: d["config"].update(extra=1), "config_hash"),
    ],
    ids=["missing", "enum", "type", "nested-type", "nested-missing", "item-type", "interval", "unknown",
         "version", "config-hash"],
)
def test_manifest_errors_name_file_and_field(tmp_path, edit, field):
    p = _corrupt_manifest(tmp_path, edit)
    with pytest.raises(ManifestError) as err:
        Manifest.load(p)
    assert err.value.field == field
    assert str(p) in str(err.value) and repr(field) in str(err.value)


def test_manifest_error_missing_file_and_bad_json(tmp_path):
    with pytest.raises(ManifestError, match="not found"):
        Manifest.load(tmp_path / MANIFEST_NAME)
    (tmp_path / MANIFEST_NAME).write_text('{"kind": "sweeps",')
    with pytest.raises(ManifestError, match=r"invalid JSON at line 1") as err:
        Manifest.load(tmp_path / MANIFEST_NAME)
    assert str(tmp_path / MANIFEST_NAME) in str(err.value)
    (tmp_path / MANIFEST_NAME).write_text("[]")
    with pytest.raises(ManifestError, match="expected object"):
        Manifest.load(tmp_path / MANIFEST_NAME)


def test_manifest_write_refuses_invalid(tmp_path):
    m = Manifest.for_kind(SWEEPS, status="done")
    with pytest.raises(ManifestError) as err:
        m.write(tmp_path / MANIFEST_NAME)
    assert err.value.field == "status"
    with pytest.raises(ManifestError, match="config"):
        Manifest.for_kind(SWEEPS, config={"x": float("nan")})
    m = Manifest.for_kind(SWEEPS, config={})
    m.config["when"] = object()  # made unserialisable after construction
    with pytest.raises(ManifestError, match="config"):
        m.write(tmp_path / MANIFEST_NAME)
    assert os.listdir(tmp_path) == []


# -- recover_shards -------------------------------------------------------------------------------
def test_recover_keeps_valid_prefix_and_deletes_the_rest(tmp_path):
    ids = [f"v{i}" for i in range(4)]
    m = build_dataset(tmp_path, ids=ids, status="in_progress")
    assert len(m.shards) == 4
    bad = tmp_path / m.shards[2].path
    data = bytearray(bad.read_bytes())
    data[100] ^= 0xFF
    bad.write_bytes(bytes(data))
    (tmp_path / ".sweeps-00004.parquet.123.tmp").write_bytes(b"partial")
    (tmp_path / "sweeps-00009.parquet").write_bytes(b"stray")
    (tmp_path / "notes.txt").write_text("keep me")

    kept = recover_shards(tmp_path, m)
    assert kept == m.shards[:2]
    assert sorted(os.listdir(tmp_path)) == [MANIFEST_NAME, "notes.txt", "sweeps-00000.parquet", "sweeps-00001.parquet"]
    assert next_shard_index(kept, "sweeps") == 2

    # resume: re-do the instances that were not kept, then the dataset validates
    m.shards = kept
    done = set(m.shard_keys())
    table = make_sweep_table(ids)
    with ShardWriter(tmp_path, SWEEPS, max_rows=6, start_index=2, on_close=m.shards.append) as w:
        for g in groups_of(table):
            if g.column("instance_id")[0].as_py() not in done:
                w.write(g)
    m.status = "complete"
    m.write(tmp_path)
    report = validate_dataset(tmp_path)
    assert report.ok, report.render_text()


def test_recover_stops_at_missing_file_and_keeps_all_when_intact(tmp_path):
    m = build_dataset(tmp_path, ids=["a", "b", "c"])
    assert recover_shards(tmp_path, m) == m.shards
    (tmp_path / m.shards[1].path).unlink()
    assert recover_shards(tmp_path, m) == m.shards[:1]
    assert not (tmp_path / m.shards[2].path).exists()


# -- validate -------------------------------------------------------------------------------------
def test_validate_passes_on_valid_dataset(tmp_path):
    build_dataset(tmp_path)
    report = validate_dataset(tmp_path)
    assert report.ok and report.issues == [], report.render_text()
    assert report.stats == {"shards": 3, "rows": 18, "instances": 3, "points": 18 * 50,
                            "bytes": sum(p.stat().st_size for p in tmp_path.glob("*.parquet"))}
    for name in ("shard.sha256", "rows.finite", "rows.points_bound", "rows.one_side", "rows.sweeps",
                 "rows.sensor_origin", "rows.list_length", "rows.pose_range", "rows.pose_height"):
        assert name in report.checks_run
    text = report.render_text()
    assert text.startswith("OK") and "rows.one_side" in text
    d = json.loads(report.to_json())
    assert d["ok"] is True and d["issues"] == []


def test_validate_excludes_failed_instances(tmp_path):
    build_dataset(
        tmp_path, make_sweep_table(["a", "b"]), ids=["a", "b"],
        failures=[{"instance_id": "c", "source": "procedural:c", "reason": "not watertight"}],
    )
    m = Manifest.load(tmp_path)
    m.sources.append(source_of("c"))
    m.write(tmp_path)
    assert validate_dataset(tmp_path).ok


def test_validate_missing_manifest(tmp_path):
    report = validate_dataset(tmp_path)
    assert checks(report) == {"manifest.present"} and not report.ok


def test_validate_unparsable_manifest(tmp_path):
    _corrupt_manifest(tmp_path, lambda d: d.pop("shards"))
    report = validate_dataset(tmp_path)
    assert checks(report) == {"manifest.parse"}
    assert "'shards'" in report.errors[0].detail


def test_validate_in_progress_manifest(tmp_path):
    build_dataset(tmp_path, status="in_progress")
    report = validate_dataset(tmp_path)
    assert checks(report) == {"manifest.status"}
    assert "interrupted run; re-run the command to resume" in report.errors[0].detail


def test_validate_in_progress_still_checks_written_instances(tmp_path):
    table = mutate(make_sweep_table(IDS[:2]), lambda rows: rows.pop(9))  # car-b sweep 3; car-c not yet written
    build_dataset(tmp_path, table, status="in_progress")
    report = validate_dataset(tmp_path)
    assert checks(report) == {"manifest.status", "rows.sweeps"}
    (issue,) = report.by_check("rows.sweeps")
    assert "'car-b'" in issue.detail


def test_validate_failed_instance_with_rows_is_a_warning(tmp_path):
    build_dataset(tmp_path, failures=[{"instance_id": "car-a", "source": "procedural:car-a", "reason": "late"}])
    report = validate_dataset(tmp_path)
    assert report.ok and checks(report, "warning") == {"rows.failed_instance"}


def test_validate_unknown_kind(tmp_path):
    build_dataset(tmp_path)
    m = Manifest.load(tmp_path)
    m.kind = "meshes"
    m.write(tmp_path)
    assert "manifest.kind" in checks(validate_dataset(tmp_path))


def test_validate_missing_shard_file(tmp_path):
    build_dataset(tmp_path)
    first_shard(tmp_path).unlink()
    report = validate_dataset(tmp_path)
    assert checks(report) == {"shard.exists"}


def test_validate_truncated_shard(tmp_path):
    build_dataset(tmp_path)
    p = first_shard(tmp_path)
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
    report = validate_dataset(tmp_path)
    assert {"shard.readable", "shard.size"} <= checks(report)
    assert report.by_check("shard.readable")[0].file == p.name


def test_validate_flipped_byte(tmp_path):
    build_dataset(tmp_path)
    p = first_shard(tmp_path)
    data = bytearray(p.read_bytes())
    data[len(data) // 2] ^= 0x01
    p.write_bytes(bytes(data))
    report = validate_dataset(tmp_path)
    assert "shard.sha256" in checks(report)
    assert "shard.size" not in checks(report)


def test_validate_unlisted_parquet_is_a_warning(tmp_path):
    build_dataset(tmp_path)
    pq.write_table(make_sweep_table(["z"]), tmp_path / "stray.parquet")
    (tmp_path / ".sweeps-00009.parquet.1.tmp").write_bytes(b"x")
    report = validate_dataset(tmp_path)
    assert report.ok
    assert {i.file for i in report.by_check("shard.unlisted")} == {"stray.parquet", ".sweeps-00009.parquet.1.tmp"}
    assert all(i.severity == "warning" for i in report.by_check("shard.unlisted"))


def test_validate_metadata_mismatch(tmp_path):
    build_dataset(tmp_path, ids=["a"])
    table = make_sweep_table(["b"]).replace_schema_metadata({KIND_KEY: b"sweeps", VERSION_KEY: b"0.9"})
    add_raw_shard(tmp_path, "sweeps-00001.parquet", table)
    report = validate_dataset(tmp_path)
    assert "shard.metadata" in checks(report)
    assert any("0.9" in i.detail for i in report.by_check("shard.metadata"))
    no_meta = tmp_path / "sweeps-00002.parquet"
    add_raw_shard(tmp_path, no_meta.name, make_sweep_table(["c"]))
    assert any("lacks" in i.detail for i in validate_dataset(tmp_path).by_check("shard.metadata"))


def test_validate_schema_mismatch_names_column(tmp_path):
    build_dataset(tmp_path, ids=["a"])
    table = make_sweep_table(["b"]).drop_columns(["intensity"])
    table = table.set_column(table.schema.get_field_index("ring"), "ring", table.column("ring").cast(pa.list_(pa.int32())))
    add_raw_shard(tmp_path, "sweeps-00001.parquet", table.replace_schema_metadata(SWEEPS.with_metadata().metadata))
    report = validate_dataset(tmp_path)
    details = " | ".join(i.detail for i in report.by_check("shard.schema"))
    assert "missing column 'intensity'" in details and "column 'ring' has type" in details


def test_validate_row_count_and_keys_mismatch(tmp_path):
    build_dataset(tmp_path)
    m = Manifest.load(tmp_path)
    m.shards[0] = dataclasses.replace(m.shards[0], rows=m.shards[0].rows + 1)
    m.shards[1] = dataclasses.replace(m.shards[1], keys=["someone-else"])
    m.write(tmp_path)
    report = validate_dataset(tmp_path)
    assert checks(report) == {"shard.rows", "shard.keys"}


def test_validate_nan_points(tmp_path):
    def poison(rows):
        rows[7]["points"][3] = [float("nan"), 0.0, float("nan")]

    table = mutate(make_sweep_table(IDS), poison)
    build_dataset(tmp_path, table)
    report = validate_dataset(tmp_path)
    assert checks(report) == {"rows.finite"}
    (issue,) = report.by_check("rows.finite")
    assert "'car-b'" in issue.detail and "sweep 1" in issue.detail and "2 non-finite" in issue.detail


def test_validate_nan_pose(tmp_path):
    table = mutate(make_sweep_table(IDS), lambda rows: rows[0].update(height=float("nan")))
    build_dataset(tmp_path, table)
    report = validate_dataset(tmp_path)
    assert checks(report) == {"rows.finite"}
    assert "height" in report.errors[0].detail


def test_validate_missing_sweep(tmp_path):
    table = mutate(make_sweep_table(IDS), lambda rows: rows.pop(9))  # car-b sweep 3
    build_dataset(tmp_path, table)
    report = validate_dataset(tmp_path)
    assert checks(report) == {"rows.sweeps"}
    (issue,) = report.by_check("rows.sweeps")
    assert "'car-b'" in issue.detail and "sweep 3 is missing" in issue.detail


def test_validate_missing_instance(tmp_path):
    build_dataset(tmp_path, make_sweep_table(IDS[:2]), ids=IDS)
    report = validate_dataset(tmp_path)
    assert checks(report) == {"rows.sweeps"}
    assert "'car-c' has no sweeps" in report.errors[0].detail


def test_validate_duplicate_key(tmp_path):
    table = mutate(make_sweep_table(IDS), lambda rows: rows.insert(3, dict(rows[2])))
    build_dataset(tmp_path, table, max_rows=6)
    report = validate_dataset(tmp_path)
    assert checks(report) == {"rows.duplicate"}
    assert "'car-a' sweep 2 appears 2 times" in report.errors[0].detail


def test_validate_duplicate_key_across_shards(tmp_path):
    build_dataset(tmp_path, ids=["a"])
    add_raw_shard(tmp_path, "sweeps-00001.parquet",
                  make_sweep_table(["a"], sweeps=1).replace_schema_metadata(SWEEPS.with_metadata().metadata))
    report = validate_dataset(tmp_path)
    assert "rows.duplicate" in checks(report)


def test_validate_unknown_instance(tmp_path):
    build_dataset(tmp_path, make_sweep_table(IDS + ("car-x",)), ids=IDS)
    m = Manifest.load(tmp_path)
    report = validate_dataset(tmp_path)
    assert checks(report) == {"rows.unknown_instance"}
    assert "'car-x'" in report.errors[0].detail
    assert m.shards[-1].keys == ["car-x"]


def test_validate_provenance_mismatch(tmp_path):
    table = mutate(make_sweep_table(IDS), lambda rows: rows[0].update(split="test"))
    build_dataset(tmp_path, table)
    report = validate_dataset(tmp_path)
    assert checks(report) == {"rows.provenance"}


def test_validate_point_out_of_bounds(tmp_path):
    table = mutate(make_sweep_table(IDS), lambda rows: rows[13]["points"][5].__setitem__(2, 1.75))
    build_dataset(tmp_path, table)
    report = validate_dataset(tmp_path)
    assert checks(report) == {"rows.points_bound"}
    detail = report.errors[0].detail
    assert "'car-c' sweep 1" in detail and "worst z=1.75" in detail


def _move_sensor(row, *, azimuth=None, rng=None, height=None):
    az = row["azimuth_deg"] if azimuth is None else azimuth
    r = row["range"] if rng is None else rng
    h = row["height"] if height is None else height
    row.update(azimuth_deg=az, range=r, height=h,
               sensor_origin=[r * np.cos(np.deg2rad(az)), r * np.sin(np.deg2rad(az)), h])


def test_validate_pose_out_of_range(tmp_path):
    table = mutate(make_sweep_table(IDS), lambda rows: _move_sensor(rows[4], rng=20.0))
    build_dataset(tmp_path, table)
    report = validate_dataset(tmp_path)
    assert checks(report) == {"rows.pose_range"}
    assert "range 20 outside [3, 15]" in report.errors[0].detail


def test_validate_height_out_of_range(tmp_path):
    table = mutate(make_sweep_table(IDS), lambda rows: _move_sensor(rows[4], height=1.5))
    build_dataset(tmp_path, table)
    assert checks(validate_dataset(tmp_path)) == {"rows.pose_height"}


def test_validate_both_sides(tmp_path):
    def flip(rows):
        _move_sensor(rows[2], azimuth=-rows[2]["azimuth_deg"])

    table = mutate(make_sweep_table(IDS), flip)
    build_dataset(tmp_path, table)
    report = validate_dataset(tmp_path)
    assert checks(report) == {"rows.one_side"}
    assert "'car-a'" in report.errors[0].detail


def test_validate_sensor_origin_inconsistent(tmp_path):
    table = mutate(make_sweep_table(IDS), lambda rows: rows[1].update(sensor_origin=[0.0, 0.0, 1.0]))
    build_dataset(tmp_path, table)
    assert checks(validate_dataset(tmp_path)) == {"rows.sensor_origin"}


def test_validate_list_length_mismatch(tmp_path):
    table = mutate(make_sweep_table(IDS), lambda rows: rows[5]["intensity"].pop())
    build_dataset(tmp_path, table)
    report = validate_dataset(tmp_path)
    assert checks(report) == {"rows.list_length"}
    detail = report.errors[0].detail
    assert "'car-a' sweep 5" in detail and "intensity has 49 entries, num_points is 50" in detail


def test_validate_caps_repeated_issues(tmp_path):
    def poison(rows):
        for row in rows:
            row["points"][0] = [float("nan")] * 3

    build_dataset(tmp_path, mutate(make_sweep_table([f"v{i}" for i in range(5)]), poison),
                  ids=[f"v{i}" for i in range(5)], max_rows=30)
    report = validate_dataset(tmp_path)
    finite = report.by_check("rows.finite")
    assert len(finite) == 21 and "10 more" in finite[-1].detail
    assert report.counts()["rows.finite"]["error"] == 21
    assert "rows.finite" in report.render_text()


def test_validate_totals_mismatch_is_a_warning(tmp_path):
    build_dataset(tmp_path)
    m = Manifest.load(tmp_path)
    m.totals["sweeps"] = 17
    m.write(tmp_path)
    report = validate_dataset(tmp_path)
    assert report.ok and checks(report, "warning") == {"manifest.totals"}


# -- dataset definitions --------------------------------------------------------------------------
def test_default_dataset_definition():
    assert "procedural_default" in list_dataset_definitions()
    d = load_dataset_definition("procedural_default")
    assert d == DatasetDefinition(
        name="procedural_default", description=d.description, meshes="procedural:24", lidar="waymo",
        sweeps_per_instance=6, seed=0, splits={"train": 0.75, "test": 0.25},
    )
    assert hash(d) == hash(load_dataset_definition("procedural_default"))


def test_dataset_definition_from_path_and_errors(tmp_path):
    good = tmp_path / "mine.toml"
    good.write_text('meshes = "procedural:4"\nseed = 3\n[splits]\nall = 1.0\n')
    d = load_dataset_definition(good)
    assert d.name == "mine" and d.seed == 3 and d.splits == {"all": 1.0}

    cases = {
        'meshes = "m"\ncolour = 1\n[splits]\na = 1.0\n': "'colour'",
        'meshes = "m"\n[splits]\na = 0.5\nb = 0.6\n': "'splits'",
        'meshes = "m"\n[splits]\na = 1.5\n': "'splits.a'",
        'meshes = "m"\n[splits]\na = "half"\n': "'splits.a'",
        'meshes = "m"\nseed = "0"\n[splits]\na = 1.0\n': "'seed'",
        '[splits]\na = 1.0\n': "'meshes'",
        'meshes = \n': "invalid TOML",
    }
    for i, (text, key) in enumerate(cases.items()):
        p = tmp_path / f"bad{i}.toml"
        p.write_text(text)
        with pytest.raises(DatasetDefinitionError) as err:
            load_dataset_definition(p)
        assert key in str(err.value) and str(p) in str(err.value), (text, str(err.value))
    with pytest.raises(DatasetDefinitionError, match="unknown dataset definition 'nope'.*procedural_default"):
        load_dataset_definition("nope")


def test_assign_split_is_deterministic_and_order_free():
    d = load_dataset_definition("procedural_default")
    ids = [f"inst-{i:04d}" for i in range(2000)]
    first = {i: assign_split(i, d) for i in ids}
    assert {i: assign_split(i, d) for i in reversed(ids)} == first
    assert assign_split("inst-0007", d) == first["inst-0007"]  # independent of other instances
    frac = sum(v == "train" for v in first.values()) / len(ids)
    assert 0.71 < frac < 0.79
    expected = int.from_bytes(hashlib.sha256(b"0:inst-0001").digest()[:8], "big") / 2**64
    assert first["inst-0001"] == ("test" if expected < 0.25 else "train")
    other_seed = dataclasses.replace(d, seed=1)
    assert {i: assign_split(i, other_seed) for i in ids} != first


def test_sweeps_of_the_older_schema_version_still_validate(tmp_path):
    """Folders written with sweep schema 1.0 (before frame_id / track_id) are read and checked as 1.0."""
    from data_manifests import shard_kind, validate_dataset

    old = shard_kind("sweeps", "1.0")
    assert old.version == "1.0" and "frame_id" not in old.schema.names and SWEEPS.version == "1.1"
    table = make_sweep_table(IDS).drop_columns(["frame_id", "track_id"])
    manifest = Manifest.for_kind(old, created_by="tests", config={"ids": list(IDS)}, expectations=dict(EXPECT),
                                 sources=[source_of(i) for i in IDS])
    with ShardWriter(tmp_path, old, max_rows=6, on_close=manifest.shards.append) as w:
        for g in groups_of(table):
            w.write(g)
    manifest.status = "complete"
    manifest.totals = {"instances": len(IDS), "sweeps": table.num_rows, "seconds": 0.5}
    manifest.write(tmp_path / MANIFEST_NAME)
    report = validate_dataset(tmp_path)
    assert report.ok, [i for i in report.issues if i.severity == "error"]
    manifest.schema_version = "0.9"
    manifest.write(tmp_path / MANIFEST_NAME)
    report = validate_dataset(tmp_path)
    assert any(i.check == "manifest.schema_version" for i in report.issues)
    with pytest.raises(KeyError, match="not readable"):
        shard_kind("sweeps", "0.9")


def test_to_numpy_matches_pyarrow():
    """data_manifests.arrow_arrays.to_numpy (no pandas) gives what ``to_numpy(zero_copy_only=False)`` gives: numbers
    of every width, booleans, strings, with and without nulls, sliced, chunked, empty."""
    import numpy as np
    import pyarrow as pa

    from data_manifests.arrow_arrays import to_numpy

    cases = [pa.array(v, t) for t in (pa.int8(), pa.int16(), pa.int32(), pa.int64(), pa.uint8(), pa.uint32(), pa.uint64(),
                                      pa.float32(), pa.float64())
             for v in ([1, 2, 3, 4, 5, 6, 7, 8, 9], [1, None, 3, 4, None, 6, 7, 8, 9], [])]
    cases += [pa.array([True, False, True, True, False, False, True, False, True, True]),
              pa.array([True, None, False, True, None, False, True, False, True]),
              pa.array(["a", "bc", None, ""]), pa.array(["x", "y"]), pa.array([], pa.string()), pa.array([], pa.bool_())]
    cases += [c.slice(3) for c in cases if len(c) > 4] + [c.slice(1, 2) for c in cases if len(c) > 4]
    chunked = [pa.chunked_array([pa.array([1.5, None]), pa.array([3.0])]), pa.chunked_array([], pa.int32()),
               pa.chunked_array([pa.array([7], pa.int64())])]
    for c in cases + chunked:
        got, want = to_numpy(c), c.to_numpy(zero_copy_only=False)
        assert got.dtype == want.dtype and got.shape == want.shape, (c.type, got, want)
        if got.dtype.kind == "f":
            np.testing.assert_array_equal(got, want)  # NaN equal to NaN
        else:
            assert got.tolist() == want.tolist(), (c.type, got, want)
