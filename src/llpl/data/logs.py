"""Parquet IO for `Log`s: one file, one row per sample of any stream (long format).

Columns: `stream` (dictionary-encoded name), `t` [s], and one column per channel named `stream.channel`,
null in rows of other streams. The log's metadata is stored as JSON under the schema metadata key `llpl`.
See docs/log-format.md.

`read_log` validates on every read (llpl.data.schema) and attaches the validation report under
`meta["validation"]`; `write_log` drops that key again, since it is recomputed on each read.
"""

from __future__ import annotations

import json
from pathlib import Path as FsPath

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from llpl.data.schema import FORMAT_VERSION, Issue, LogValidationError, validate_log
from llpl.files import atomic_write
from llpl.types import Log

META_KEY = b"llpl"


def write_log(log: Log, filename: str | FsPath) -> None:
    """Write through `llpl.files.atomic_write` (a temporary file beside it, flushed to disk, then a
    rename), so no reader and no crash sees half a log. The folder is created."""
    fn = FsPath(filename)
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
    meta = {"format_version": FORMAT_VERSION, **{k: v for k, v in log.meta.items() if k != "validation"}}
    table = pa.table(arrays).replace_schema_metadata({META_KEY: json.dumps(meta).encode()})
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink, compression="zstd")
    atomic_write(fn, sink.getvalue().to_pybytes())


def _fail(fn, message, fld=None, scope="metadata", file_row=None):
    raise LogValidationError(str(fn), [Issue(None, fld, None, message, file_row, scope)])


def read_log(filename: str | FsPath, repair: bool = False) -> Log:
    """Read and validate a log. Raises LogValidationError (a ValueError) naming the file, the stream.field
    and the row of every problem. With `repair=True` exact repairs (dropping exactly duplicated rows) are
    made and listed in `log.meta["validation"]["repairs"]`; nothing is ever changed silently."""
    fn = FsPath(filename)
    if not fn.exists():
        _fail(fn, "no such file")
    if fn.is_dir():  # pyarrow reads a folder as a dataset, which then lacked the column 'stream'
        _fail(fn, "a folder, not a log file (give the .parquet files themselves)")
    if fn.stat().st_size == 0:
        _fail(fn, "empty file (0 bytes)")
    try:
        table = pq.read_table(fn)
    except Exception as exc:  # pyarrow raises several types for truncated or foreign files
        _fail(fn, f"not a readable Parquet log (truncated or another format?): {exc}")
    try:
        meta = json.loads((table.schema.metadata or {}).get(META_KEY, b"{}"))
    except (ValueError, UnicodeDecodeError, RecursionError) as exc:
        _fail(fn, f"metadata under key 'llpl' is not valid JSON: {exc}", fld="llpl")
    if not isinstance(meta, dict):
        _fail(fn, "metadata under key 'llpl' must be a JSON object", fld="llpl")
    for col in ("stream", "t"):
        if col not in table.column_names:
            message = f"column '{col}' missing; a log has columns stream, t and stream.channel"
            _fail(fn, message, fld=col, scope="Parquet column")
    if table.num_rows == 0:
        _fail(fn, "the file holds no rows")
    stream_col = table.column("stream")
    if stream_col.null_count:
        row = int(np.flatnonzero(stream_col.is_null().to_numpy(zero_copy_only=False))[0])
        _fail(fn, "stream name is null", fld="stream", scope="Parquet column", file_row=row)
    try:  # a foreign file's column types (lists, structs) stop pyarrow here: named, not a traceback
        names = stream_col.cast(pa.string()).to_numpy(zero_copy_only=False).astype(str)
        issues = []
        t_col = table.column("t")
        streams, rows = {}, {}
        for name in dict.fromkeys(names.tolist()):
            mask = names == name
            idx = np.flatnonzero(mask)
            rows[name] = idx
            cols = {}
            for key in ["t"] + [k for k in table.column_names if k.startswith(name + ".")]:
                ch = "t" if key == "t" else key[len(name) + 1 :]
                col = (t_col if key == "t" else table.column(key)).take(pa.array(idx))
                if col.null_count:
                    null = col.is_null().to_numpy(zero_copy_only=False)
                    i = int(np.flatnonzero(null)[0])
                    issues.append(
                        Issue(name, ch, i, f"null value ({int(null.sum())} such rows)", int(idx[i]))
                    )
                    continue
                cols[ch] = col.to_numpy(zero_copy_only=False)
            streams[name] = cols
    except pa.ArrowException as exc:
        _fail(fn, f"not a log of llpl's format (a column of another type): {exc}", scope="Parquet column")
    if issues:
        raise LogValidationError(str(fn), issues)
    log, report = validate_log(Log(streams, meta), str(fn), repair, rows)
    log.meta["validation"] = report.to_dict()
    return log
