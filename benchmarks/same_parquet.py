"""Exit 0 when two Parquet files hold the same table (schema and values; NaN equals NaN).

Run: ``.venv/bin/python benchmarks/same_parquet.py A.parquet B.parquet``
"""

from __future__ import annotations

import sys

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq


def same_array(x: pa.Array, y: pa.Array) -> bool:
    if pa.types.is_list(x.type) or pa.types.is_large_list(x.type):
        return x.offsets.equals(y.offsets) and same_array(x.flatten(), y.flatten())
    if pa.types.is_floating(x.type):
        return bool(np.array_equal(x.to_numpy(), y.to_numpy(), equal_nan=True))
    return bool(x.equals(y))


def main() -> None:
    a, b = (pq.ParquetFile(p) for p in sys.argv[1:3])
    if a.schema_arrow != b.schema_arrow or a.metadata.num_rows != b.metadata.num_rows:
        print(f"different: schema or rows ({a.metadata.num_rows} vs {b.metadata.num_rows})")
        raise SystemExit(1)
    for name in a.schema_arrow.names:
        x = a.read(columns=[name]).column(0).combine_chunks()
        y = b.read(columns=[name]).column(0).combine_chunks()
        if not same_array(x, y):
            print(f"different: column {name}")
            raise SystemExit(1)
    print(f"same: {a.metadata.num_rows:,} rows, {len(a.schema_arrow.names)} columns")


if __name__ == "__main__":
    main()
