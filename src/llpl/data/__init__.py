"""Driving logs: schema and validation, Parquet IO, importers, features (eq. 4-6) and datasets."""

from llpl.data.logs import read_log, write_log
from llpl.data.schema import LogValidationError, ValidationReport, check_log, validate_log

__all__ = [
    "LogValidationError",
    "ValidationReport",
    "check_log",
    "read_log",
    "validate_log",
    "write_log",
]
