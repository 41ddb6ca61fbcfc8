"""Arrow arrays and tables built straight from numpy buffers.

``pa.array`` and ``pa.table`` look for pandas objects among their arguments, and that check
imports pandas (about half a second) in every ingest process. The tables ingest writes are
plain numeric, boolean and dictionary-of-string columns, so they are assembled here with
``Array.from_buffers`` instead: the same types, values and nulls, so the same Parquet bytes.
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa

_NUMPY = {
    pa.int8(): np.int8,
    pa.int16(): np.int16,
    pa.int32(): np.int32,
    pa.int64(): np.int64,
    pa.float32(): np.float32,
    pa.float64(): np.float64,
}


def _validity(mask: np.ndarray | None) -> tuple[pa.Buffer | None, int]:
    if mask is None or not mask.any():
        return None, 0
    return pa.py_buffer(np.packbits(~mask, bitorder="little")), int(mask.sum())


def array(values: np.ndarray, type_: pa.DataType, mask: np.ndarray | None = None) -> pa.Array:
    """A numeric or boolean array of ``type_`` (values cast to its numpy dtype; they are in
    range by construction); ``mask`` marks nulls."""
    values = np.asarray(values)
    if pa.types.is_boolean(type_):
        data = np.packbits(values.astype(bool, copy=False), bitorder="little")
    else:
        data = np.ascontiguousarray(values, dtype=_NUMPY[type_])
    validity, nulls = _validity(mask)
    return pa.Array.from_buffers(
        type_, len(values), [validity, pa.py_buffer(data)], null_count=nulls
    )


def strings(values: list[str]) -> pa.Array:
    """A UTF-8 string array."""
    encoded = [v.encode() for v in values]
    offsets = np.zeros(len(encoded) + 1, dtype=np.int32)
    np.cumsum(np.fromiter(map(len, encoded), np.int64, count=len(encoded)), out=offsets[1:])
    return pa.Array.from_buffers(
        pa.string(), len(encoded), [None, pa.py_buffer(offsets), pa.py_buffer(b"".join(encoded))]
    )


def dictionary(
    codes: np.ndarray, names: list[str], mask: np.ndarray | None = None
) -> pa.DictionaryArray:
    """int32 codes into ``names``; ``mask`` marks nulls."""
    return pa.DictionaryArray.from_arrays(array(codes, pa.int32(), mask), strings(names))


def table(columns: dict[str, pa.Array], schema: pa.Schema) -> pa.Table:
    """The columns in ``schema``'s order, with its types and metadata."""
    return pa.Table.from_arrays([columns[f.name] for f in schema], schema=schema)
