"""Batch processing of many takes on one machine or a Dask cluster (``lightrig batch``, docs/batch.md).

- ``takes``: the takes a batch is given (directories, globs, list files), named as in ``DIR``;
- ``keys``: the content hash of a take and of the options, which makes a re-run skip what is done;
- ``task``: one take on a worker: processed by the one pipeline, published or quarantined once;
- ``runner``: the Dask client, the progress line, ``DIR/batch.json`` and the summary.
"""
from __future__ import annotations

from processing._lazy import attach

__getattr__, __dir__, __all__ = attach(__name__, {
    "run_batch": "processing.batch.runner", "BatchReport": "processing.batch.runner",
    "resolve_takes": "processing.batch.takes", "bake_take": "processing.batch.task", "TakeJob": "processing.batch.task",
})
