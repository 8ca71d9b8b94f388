"""LeRobot codebase v3.0 layout: path templates, stat keys, the default per-frame features, and the
feature -> Arrow / Hugging Face dtype descriptions shared by the encoding writer and the cut writer
(the files of ``meta/`` are written by :mod:`.meta_writer`)."""
from __future__ import annotations

from typing import Any, Mapping

import pyarrow as pa

CODEBASE_VERSION = "v3.0"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
STAT_KEYS = ("min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99")
DEFAULT_FEATURES = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}
ARROW = {"float16": pa.float16(), "float32": pa.float32(), "float64": pa.float64(), "int8": pa.int8(),
         "int16": pa.int16(), "int32": pa.int32(), "int64": pa.int64(), "uint8": pa.uint8(), "bool": pa.bool_(),
         "string": pa.string()}


def chunk_file(i, chunks_size: int):
    """File number ``i`` -> (chunk_index, file_index) with ``chunks_size`` files per chunk folder."""
    return i // chunks_size, i % chunks_size


def hf_feature(ft: Mapping[str, Any]) -> dict:
    """The Hugging Face ``datasets`` description of a feature: ``Value`` for shape [1], a
    fixed-length ``List`` for 1-D shapes (as lerobot 0.4.4 writes them); higher shapes nest
    ``List``s (lerobot writes ``Array2D``…``Array5D`` there and casts the nested fixed-size lists to
    them on load: tests/filter/test_fixtures_and_errors.py reads a cut 2-D feature back through
    LeRobotDataset; :class:`~.writer.LeRobotV3Writer` refuses them, the cut meets them in v2.1 sources)."""
    shape = list(ft["shape"])
    if shape == [1]:
        return {"dtype": ft["dtype"], "_type": "Value"}
    inner: dict = {"dtype": ft["dtype"], "_type": "Value"}
    for s in reversed(shape):
        inner = {"feature": inner, "length": s, "_type": "List"}
    return inner


def is_list_type(t: pa.DataType) -> bool:
    """A list, large list or fixed-size list Arrow type (a per-frame vector / matrix column)."""
    return pa.types.is_list(t) or pa.types.is_large_list(t) or pa.types.is_fixed_size_list(t)


def row_matrix(col: pa.ChunkedArray | pa.Array):
    """The rows of a column as a numpy matrix [rows, values per row]: nested lists (a feature of any
    shape) flattened down to the scalars."""
    a = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
    n = len(a)
    while is_list_type(a.type):
        a = a.flatten()
    return a.to_numpy(zero_copy_only=False).reshape(n, -1)


def arrow_type(ft: Mapping[str, Any], fallback: pa.DataType | None = None) -> pa.DataType:
    """Arrow type of a feature's column: the scalar type, nested in fixed-size lists per
    dimension. An unknown dtype is a KeyError, or ``fallback`` when given."""
    t = ARROW[ft["dtype"]] if fallback is None else ARROW.get(ft["dtype"], fallback)
    shape = list(ft["shape"])
    if shape == [1]:
        return t
    for s in reversed(shape):
        t = pa.list_(t, s)
    return t
