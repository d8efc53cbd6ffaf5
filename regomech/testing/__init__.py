"""Helpers for tests and shipped synthetic datasets (not used by the pipeline)."""
