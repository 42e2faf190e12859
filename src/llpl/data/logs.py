"""Parquet IO for `Log`s: one file, one row per sample of any stream (long format).

Columns: `stream` (dictionary-encoded name), `t` [s], and one column per channel named `stream.channel`,
null in rows of other streams. The log's metadata is stored as JSON under the schema metadata key `llpl`.
See docs/log-format.md.
"""

from __future__ import annotations

import json
from pathlib import Path as FsPath

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from llpl.types import Log

META_KEY = b"llpl"
FORMAT_VERSION = 1


def write_log(log: Log, filename: str | FsPath) -> None:
    """Write atomically (temporary file, then rename), so a crash never leaves half a log."""
    fn = FsPath(filename)
    fn.parent.mkdir(parents=True, exist_ok=True)
    names, ts, columns = [], [], {}
    total = sum(len(s["t"]) for s in log.streams.values())
    offset = 0
    for name, stream in log.streams.items():
        n = len(stream["t"])
        names.extend([name] * n)
        ts.append(np.asarray(stream["t"], dtype=np.float64))
        for ch, values in stream.items():
            if ch == "t":
                continue
            values = np.asarray(values)
            col = columns.setdefault(
                f"{name}.{ch}", (np.zeros(total, dtype=values.dtype), np.ones(total, bool))
            )
            col[0][offset : offset + n] = values
            col[1][offset : offset + n] = False
        offset += n
    arrays = {
        "stream": pa.array(names, pa.string()).dictionary_encode(),
        "t": pa.array(np.concatenate(ts) if ts else np.zeros(0)),
    }
    for key, (values, mask) in columns.items():
        arrays[key] = pa.array(values, mask=mask)
    meta = {"format_version": FORMAT_VERSION, **log.meta}
    table = pa.table(arrays).replace_schema_metadata({META_KEY: json.dumps(meta).encode()})
    tmp = fn.with_name(fn.name + ".tmp")
    pq.write_table(table, tmp, compression="zstd")
    tmp.replace(fn)


def read_log_unvalidated(filename: str | FsPath) -> Log:
    """Read a log without validation (use `llpl.data.read_log` for validated reading)."""
    table = pq.read_table(filename)
    meta = json.loads((table.schema.metadata or {}).get(META_KEY, b"{}"))
    stream = table.column("stream").to_numpy(zero_copy_only=False).astype(str)
    t = table.column("t").to_numpy()
    streams: dict[str, dict[str, np.ndarray]] = {}
    for name in dict.fromkeys(stream.tolist()):
        mask = stream == name
        cols = {"t": t[mask]}
        for key in table.column_names:
            if key.startswith(name + "."):
                cols[key[len(name) + 1 :]] = table.column(key).to_numpy(zero_copy_only=False)[mask]
        streams[name] = cols
    return Log(streams, meta)
