"""`aap.Dataset` over a folder written by `aap dataset generate`."""

import json
import os

import numpy as np
import pyarrow.parquet as pq
import pytest

import aap
from conftest import ROOT


@pytest.fixture(scope="module")
def data(tmp_path_factory, run_aap):
    d = tmp_path_factory.mktemp("data") / "shards"
    run_aap("dataset", "generate", "--config", os.path.join(ROOT, "assets", "configs", "dataset.toml"),
            "--set", "episodes=4", "--set", "episodes_per_shard=2", "--set", "max_steps=20", "--out", d)
    return d


def test_manifest_table_episodes_and_windows(data):
    ds = aap.Dataset(data)
    m = ds.manifest
    assert len(ds) == m["total_episodes"] == 4 and len(ds.shards) == 2
    t = ds.table()
    assert t.num_rows == m["total_rows"]
    assert t.column_names == pq.read_schema(ds.shards[0]).names
    ids = ds.episode_ids()
    assert len(ids) == 4
    e = ds.episode(int(ids[0]))
    n = len(e["step"])
    w, h = ds.frames["width"], ds.frames["height"]
    assert e["rgb"].shape == (n, h, w, 3) and e["rgb"].dtype == np.uint8
    assert e["rgb"].std() > 0
    assert list(e["step"]) == sorted(e["step"])
    # Frames are decoded by the trainer's own decoder: the same bytes in
    # the same order give the same pixels.
    blobs = t.filter(t.column("episode_id") == ids[0]).sort_by("step").column("rgb").to_pylist()
    np.testing.assert_array_equal(ds.decode_rgb(blobs), e["rgb"])
    wins = list(ds.windows(4))
    assert wins and all(len(x["step"]) == 4 for x in wins)
    assert all(x["rgb"].shape == (4, h, w, 3) for x in wins)


def test_a_truncated_shard_is_an_error_naming_it(data, tmp_path):
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(data, bad)
    shard = json.load(open(bad / "manifest.json"))["shards"][0]["file"]
    with open(bad / shard, "r+b") as f:
        f.truncate(100)
    with pytest.raises(RuntimeError, match=shard):
        aap.Dataset(bad)
    with pytest.raises(RuntimeError, match="manifest"):
        aap.Dataset(tmp_path)


def test_hugging_face_datasets_decodes_frames_as_images(tmp_path, run_aap, monkeypatch):
    import datasets

    monkeypatch.setenv("HF_DATASETS_OFFLINE", "1")
    d = tmp_path / "shards"
    run_aap("dataset", "generate", "--config", os.path.join(ROOT, "assets", "configs", "dataset.toml"),
            "--set", "episodes=2", "--set", "episodes_per_shard=1", "--set", "max_steps=10",
            "--set", "depth=true", "--set", "free_space=true", "--out", d)
    files = sorted(str(p) for p in d.glob("shard-*.parquet"))
    hf = datasets.load_dataset("parquet", data_files=files, split="train", cache_dir=str(tmp_path / "cache"))
    assert isinstance(hf.features["rgb"], datasets.Image)
    assert isinstance(hf.features["depth"], datasets.Image)
    assert hf.features["action"].dtype == "uint8"
    # free_space: five float32 a row, as pyarrow reads them.
    free = hf.features["free_space"]
    assert free.length == 5 and free.feature.dtype == "float32"
    ours = aap.Dataset(d)
    t = ours.table()
    assert hf.column_names == t.column_names and len(hf) == t.num_rows
    # The first frame: PIL's decoding through `datasets` equals the trainer's decoder.
    first = t.sort_by([("episode_id", "ascending"), ("step", "ascending")])
    row = hf.sort(["episode_id", "step"])[0]
    w, h = ours.frames["width"], ours.frames["height"]
    assert row["rgb"].size == (w, h)
    want = ours.decode_rgb(first.column("rgb").to_pylist()[:1])[0]
    np.testing.assert_array_equal(np.asarray(row["rgb"].convert("RGB")), want)
    np.testing.assert_allclose(row["free_space"], first.column("free_space")[0].as_py())
    assert all(0.0 <= m <= 3.0 for m in row["free_space"])
    depth = np.asarray(row["depth"])
    assert depth.shape == (h, w) and depth.max() > 0
