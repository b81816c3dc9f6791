"""Batch registration of many scans (``shert batch``): manifest rows -> per-scan results,
reports and fitted parameters, resumable, on local worker processes (``pool``) or a Ray
cluster (``ray_runner``), summarised as CSV and PNG (``summary``)."""
from __future__ import annotations

from .run import run_batch

__all__ = ["run_batch"]
