"""Driving logs: schema and validation, Parquet IO, importers, features (eq. 4-6) and datasets."""
