"""The RAW bench's rows (stage raw_merge): finite, and lightrig's RAW merge the closer to the truth.

Errors only: run times are the benchmark's to report, never a test's to assert."""
import math

import pytest

pytest.importorskip("rawpy")


def test_raw_bench_rows_are_finite_and_lightrig_is_the_closest():
    from rig.bench import STAGE_MODULES
    from rig.benchmarks.raw_bench import run

    assert "raw_merge" in STAGE_MODULES
    rows = run(quick=True)
    assert len(rows) == 4 and all(r["stage"] == "raw_merge" for r in rows)
    assert all(math.isfinite(r["seconds"]) and r["seconds"] > 0 and math.isfinite(r["error"]) for r in rows)
    ours = next(r for r in rows if r["method"].startswith("lightrig RAW merge (mosaic, bilinear)"))
    peers = [r for r in rows if r["peer"]]
    assert len(peers) == 2 and all(ours["error"] < p["error"] for p in peers), rows
    assert ours["absolute_log10_rms"] < 0.02  # the RAW merge's own units, no fitted scale
