"""The dataset format: round trip, third-party readers, and every corruption the loader names."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest
from gemsmpc.fileio import sha256_file
from gemsmpc.plant.campaign import run_campaign
from gemsmpc.plant.dataset import (
    COLUMNS,
    METADATA_KEY,
    DatasetError,
    load_dataset,
    write_dataset,
)
from gemsmpc.plant.engine import VirtualEngine

N = 1000


@pytest.fixture(scope="module")
def camp():
    return run_campaign(N, seed=11, progress=False, engine=VirtualEngine())


@pytest.fixture(scope="module")
def written(camp, tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("ds") / "campaign"
    write_dataset(camp, d)
    return d


@pytest.fixture
def copy(written, tmp_path) -> Path:
    d = tmp_path / "copy"
    shutil.copytree(written, d)
    return d


def _rewrite(d: Path, edit) -> None:
    """Replace the parquet table by edit(table) (schema metadata kept) and make metadata.json
    vouch for the new file, so that only the check under test can fail."""
    path = d / "campaign.parquet"
    table = pq.read_table(path)
    meta = table.schema.metadata
    new = edit(table)
    new = new.replace_schema_metadata(meta)
    pq.write_table(new, path)
    js = json.loads((d / "metadata.json").read_text())
    js["file_sha256"] = sha256_file(path)
    (d / "metadata.json").write_text(json.dumps(js))


def _edit_json(d: Path, **changes) -> None:
    js = json.loads((d / "metadata.json").read_text())
    js.update(changes)
    (d / "metadata.json").write_text(json.dumps(js))


def test_round_trip(camp, written):
    ds = load_dataset(written)
    assert len(ds) == N
    for name in ("x", "u", "x_next", "misfire", "safety", "is_train", "cycle"):
        got, want = getattr(ds, name), getattr(camp, name)
        assert got.dtype == want.dtype and np.array_equal(got, want), name
        assert not got.flags.writeable
    assert ds.x.shape == (N, 3) and ds.misfire.dtype == np.bool_
    m = ds.metadata
    assert m["seed"] == 11 and m["n_cycles"] == N
    assert m["engine_version"] == str(VirtualEngine.VERSION)
    assert m["split"] == {"rule": m["split"]["rule"], "n_train": 800, "n_test": 200}
    assert m["counts"] == camp.counts
    assert m["settings"]["input_low"] == [172.0, 0.5, 0.0]
    assert m["settings"]["state_high"] == [13.0, 4.5, 5.0]
    assert m["file_sha256"] == sha256_file(written / "campaign.parquet")
    assert [op["ca50"] for op in m["operating_point_counts"]] == [7.0, 2.0]
    assert "gemsmpc_version" in m and m["schema_version"] == 2
    # no temp files left behind by the atomic writer
    assert sorted(p.name for p in written.iterdir()) == ["campaign.parquet", "metadata.json"]


def test_train_test_subsets(written):
    ds = load_dataset(written)
    tr, te = ds.train(), ds.test()
    assert len(tr) == 800 and len(te) == 200
    assert np.all(tr.is_train) and not np.any(te.is_train)
    assert tr.cycle[-1] < te.cycle[0]
    assert np.array_equal(te.x, ds.x[800:])
    valid = ds.valid_mask()
    assert not np.any(ds.misfire[valid]) and np.all(ds.x[valid, 1] >= 0.5)
    with pytest.raises(ValueError, match="mask"):
        ds.subset(np.ones(3, dtype=bool))


def test_parquet_metadata_matches_json(written):
    inner = json.loads(pq.read_schema(written / "campaign.parquet").metadata[METADATA_KEY])
    outer = json.loads((written / "metadata.json").read_text())
    for k, v in inner.items():
        assert outer[k] == v, k
    assert set(outer) - set(inner) == {"file_sha256", "file_bytes", "generation"}


def test_pandas_and_polars_read_it(camp, written):
    import pandas as pd
    import polars as pl

    df = pd.read_parquet(written / "campaign.parquet")
    assert list(df.columns) == list(COLUMNS)
    assert df["misfire"].dtype == bool and df["cycle"].dtype == np.int64
    assert np.array_equal(df[["nvo", "tf", "tw"]].to_numpy(), camp.u)
    assert (df["split"] == "train").sum() == 800
    pf = pl.read_parquet(written / "campaign.parquet")
    assert pf.columns == list(COLUMNS)
    assert pf.schema["ca50_next"] == pl.Float64 and pf.schema["safety"] == pl.Boolean
    assert np.array_equal(pf["ca50_next"].to_numpy(), camp.x_next[:, 0])


def test_write_refuses_nan(camp, tmp_path):
    import dataclasses

    x = camp.x.copy()
    x[5, 1] = np.nan
    with pytest.raises(DatasetError, match="NaN"):
        write_dataset(dataclasses.replace(camp, x=x), tmp_path / "bad")


def test_missing_directory_and_files(copy, tmp_path):
    with pytest.raises(DatasetError, match="does not exist"):
        load_dataset(tmp_path / "nowhere")
    with pytest.raises(DatasetError, match="not a directory"):
        load_dataset(copy / "metadata.json")
    (copy / "metadata.json").unlink()
    with pytest.raises(DatasetError, match="missing file metadata.json"):
        load_dataset(copy)
    (copy / "campaign.parquet").unlink()
    with pytest.raises(DatasetError, match="missing file campaign.parquet"):
        load_dataset(copy)


def test_truncated_file(copy):
    path = copy / "campaign.parquet"
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(DatasetError, match="truncated or corrupt"):
        load_dataset(copy)


def test_garbage_file(copy):
    (copy / "campaign.parquet").write_bytes(b"not a parquet file at all" * 100)
    with pytest.raises(DatasetError, match="truncated or corrupt"):
        load_dataset(copy)


def test_flipped_bytes_inside(copy):
    path = copy / "campaign.parquet"
    data = bytearray(path.read_bytes())
    mid = len(data) // 2
    data[mid : mid + 16] = bytes(b ^ 0xFF for b in data[mid : mid + 16])
    path.write_bytes(bytes(data))
    with pytest.raises(DatasetError, match="SHA-256 mismatch|truncated or corrupt"):
        load_dataset(copy)


def test_invalid_metadata_json(copy):
    (copy / "metadata.json").write_text("{not json")
    with pytest.raises(DatasetError, match="metadata.json is not valid JSON"):
        load_dataset(copy)


def test_missing_column(copy):
    _rewrite(copy, lambda t: t.drop_columns(["tw"]))
    with pytest.raises(DatasetError, match="missing column 'tw'"):
        load_dataset(copy)


def test_wrong_dtype(copy):
    def edit(t: pa.Table) -> pa.Table:
        i = t.schema.get_field_index("cycle")
        return t.set_column(i, "cycle", pc.cast(t.column("cycle"), pa.float64()))

    _rewrite(copy, edit)
    with pytest.raises(DatasetError, match="column 'cycle' has type double, expected int64"):
        load_dataset(copy)


def test_wrong_dtype_float32(copy):
    def edit(t: pa.Table) -> pa.Table:
        i = t.schema.get_field_index("imep")
        return t.set_column(i, "imep", pc.cast(t.column("imep"), pa.float32()))

    _rewrite(copy, edit)
    with pytest.raises(DatasetError, match="column 'imep' has type float, expected double"):
        load_dataset(copy)


def test_unexpected_column(copy):
    _rewrite(copy, lambda t: t.append_column("extra", pa.array(np.zeros(t.num_rows))))
    with pytest.raises(DatasetError, match="unexpected columns"):
        load_dataset(copy)


def test_hash_mismatch(copy):
    _edit_json(copy, file_sha256="0" * 64)
    with pytest.raises(DatasetError, match="SHA-256 mismatch"):
        load_dataset(copy)


def test_row_count_mismatch(copy):
    _rewrite(copy, lambda t: t.slice(0, N - 10))
    with pytest.raises(DatasetError, match="row count mismatch: .* 990 rows, .* n_cycles = 1000"):
        load_dataset(copy)


def test_nan_in_data(copy):
    def edit(t: pa.Table) -> pa.Table:
        v = t.column("imep_next").to_numpy().copy()
        v[123] = np.nan
        i = t.schema.get_field_index("imep_next")
        return t.set_column(i, "imep_next", pa.array(v))

    _rewrite(copy, edit)
    with pytest.raises(DatasetError, match=r"column 'imep_next' contains 1 NaN/inf .*row 123"):
        load_dataset(copy)


def test_null_in_data(copy):
    def edit(t: pa.Table) -> pa.Table:
        v = t.column("tf").to_pylist()
        v[3] = None
        i = t.schema.get_field_index("tf")
        return t.set_column(i, "tf", pa.array(v, pa.float64()))

    _rewrite(copy, edit)
    with pytest.raises(DatasetError, match="column 'tf' has 1 null"):
        load_dataset(copy)


def test_changed_value_fails_data_digest(copy):
    def edit(t: pa.Table) -> pa.Table:
        v = t.column("ca50").to_numpy().copy()
        v[10] += 1e-9
        i = t.schema.get_field_index("ca50")
        return t.set_column(i, "ca50", pa.array(v))

    _rewrite(copy, edit)
    with pytest.raises(DatasetError, match="data digest mismatch"):
        load_dataset(copy)


def test_bad_split_values(copy):
    def edit(t: pa.Table) -> pa.Table:
        v = t.column("split").to_pylist()
        v[0] = "validation"
        i = t.schema.get_field_index("split")
        return t.set_column(i, "split", pa.array(v, pa.string()))

    _rewrite(copy, edit)
    with pytest.raises(DatasetError, match="'split' has values other than"):
        load_dataset(copy)


def test_metadata_disagreement(copy):
    _edit_json(copy, seed=12)
    with pytest.raises(DatasetError, match="metadata mismatch for key 'seed'"):
        load_dataset(copy)


def test_schema_version(copy):
    _edit_json(copy, schema_version=99)
    with pytest.raises(DatasetError, match="schema_version is 99"):
        load_dataset(copy)


def test_errors_are_value_errors():
    assert issubclass(DatasetError, ValueError)
