"""Datasets written by `aap dataset generate`, from Python.

The folder is checked as `aap` checks it (manifest, every shard present at
its listed size); rows are read with pyarrow; frames are decoded by the
same Rust code the trainer uses.
"""

from __future__ import annotations

import json
import os

import numpy as np

from . import _core


class Dataset:
    """`Dataset(path)`: `manifest` (dict), `table(columns)` (a
    `pyarrow.Table` of every shard), `episode_ids()`, `episode(id)` (one
    episode's columns as numpy arrays, frames decoded: `rgb` (T, H, W, 3)
    uint8, `depth` (T, H, W, 1) metres if stored) and `windows(length)`
    (fixed-length windows of consecutive steps, as the pretraining reads)."""

    def __init__(self, path: str | os.PathLike):
        self.path = os.fspath(path)
        self.manifest = json.loads(_core.open_dataset(self.path))
        self.frames = self.manifest["frames"]
        self._frames_json = json.dumps(self.frames)
        self.shards = [os.path.join(self.path, s["file"]) for s in self.manifest["shards"]]
        self._table = None

    def __len__(self) -> int:
        return int(self.manifest["total_episodes"])

    def __repr__(self) -> str:
        f = self.frames
        return f"Dataset({self.path!r}: {len(self)} episodes, {self.manifest['total_rows']} rows, {f['width']}x{f['height']})"

    def table(self, columns: list[str] | None = None):
        """Every shard's rows (in manifest order) as one pyarrow Table."""
        import pyarrow as pa
        import pyarrow.parquet as pq

        return pa.concat_tables([pq.read_table(s, columns=columns) for s in self.shards])

    def _rows(self):
        if self._table is None:
            self._table = self.table()
        return self._table

    def episode_ids(self) -> np.ndarray:
        ids = self._rows().column("episode_id").to_numpy()
        _, first = np.unique(ids, return_index=True)
        return ids[np.sort(first)]

    def decode_rgb(self, blobs) -> np.ndarray:
        """Encoded frames (a list of bytes, or of the image structs
        `{"bytes", "path"}` a shard stores PNG frames as) → (N, H, W, 3) uint8."""
        return _core.decode_rgb(self._frames_json, [_frame_bytes(b) for b in blobs])

    def episode(self, episode_id: int) -> dict:
        """One episode's steps as numpy arrays, in step order."""
        import pyarrow.compute as pc

        t = self._rows()
        rows = t.filter(pc.equal(t.column("episode_id"), episode_id))
        if rows.num_rows == 0:
            raise KeyError(f"{self.path}: no episode {episode_id}")
        rows = rows.sort_by("step")
        out = {}
        for name in rows.column_names:
            col = rows.column(name)
            if name == "rgb":
                out["rgb"] = self.decode_rgb(col.to_pylist())
            elif name == "depth":
                out["depth"] = _core.decode_depth(self._frames_json, [_frame_bytes(b) for b in col.to_pylist()])
            else:
                out[name] = col.to_numpy(zero_copy_only=False)
        return out

    def windows(self, length: int, stride: int | None = None):
        """Yields every window of `length` consecutive steps of one episode
        (a dict like `episode`), stepping `stride` (default `length`)."""
        stride = stride or length
        for eid in self.episode_ids():
            e = self.episode(int(eid))
            n = len(e["step"])
            for s in range(0, n - length + 1, stride):
                yield {k: v[s : s + length] for k, v in e.items()}


def _frame_bytes(b) -> bytes:
    """One stored frame's bytes: PNG frames are image structs from schema 3
    on (as Hugging Face `datasets` stores images), plain bytes before."""
    return bytes(b["bytes"] if isinstance(b, dict) else b)
