"""Datasets on disk: Parquet shards with a manifest, their schemas, readers and writers."""
