"""RAW benchmark: lightrig's RAW merge beside rawpy-developed brackets merged by OpenCV, in the same run.

    .venv/bin/python benchmarks/raw_bench.py [--quick]

A simulated Bayer sensor (``sim.raw_sensor``: shot and read noise, black level, clipping at the
full well) sees the benchmark scene of ``hdr_bench`` (smooth radiance over 3.4 decades, a sun
clipped in every frame) through 5 exposures 2 EV apart, written as DNG files. From the files to
radiance, timed as medians of interleaved runs:

- lightrig ``merge_raw``: the mosaic-domain merge (bilinear, and Malvar-He-Cutler demosaic);
- rawpy ``postprocess`` to 16-bit linear (LibRaw's AHD demosaic, no brightening), then
  ``cv2.createMergeDebevec`` with a linear response;
- rawpy ``postprocess`` to 8-bit (LibRaw's default BT.709 curve), then ``cv2.createCalibrateDebevec``
  and ``cv2.createMergeDebevec``, as a user without a RAW merge would.

Error: log-luminance RMS against the simulator's radiance after each method's best global scale
(OpenCV's scale is arbitrary), over the same pixels for every method (no photosite within 2 of them
saturated in the shortest exposure, a 4-pixel border off, every method positive and finite there).
lightrig's rows also give their absolute error (no scale: the RAW merge knows its units).
"""
from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from fractions import Fraction
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import cv2  # noqa: E402

TIMES = tuple(Fraction(1, d) for d in (16000, 4000, 1000, 250, 60))
LUMA = np.array([0.2126, 0.7152, 0.0722])


def _bracket(d: Path, h: int, w: int, seed: int):
    """DNG files of the scene through the simulated Bayer sensor; (radiance, paths, sensor)."""
    try:
        from .hdr_bench import scene
    except ImportError:
        from benchmarks.hdr_bench import scene
    from sim.dng import dng_bytes
    from sim.raw_sensor import RawSensor
    from sim.sensor import SensorModel

    sensor = RawSensor(SensorModel(k_electrons=5e4, full_well_e=20000.0, read_noise_e=3.0), black=512, white=15600)
    rad = scene(h, w, seed)
    rng = np.random.default_rng(seed)
    paths = []
    for i, t in enumerate(TIMES):
        p = d / f"frame_{i}.dng"
        p.write_bytes(dng_bytes(sensor.expose(rad, float(t), 1.0, rng), sensor.black, sensor.white, t))
        paths.append(p)
    return rad, paths, sensor


def _developed(paths, bps: int) -> list[np.ndarray]:
    import rawpy

    out = []
    for p in paths:
        with rawpy.imread(str(p)) as raw:
            kw = {"no_auto_bright": True, "output_bps": bps, "use_camera_wb": True}
            if bps == 16:
                kw["gamma"] = (1, 1)
            out.append(raw.postprocess(**kw))
    return out


def _cv_linear16(paths, t):
    frames = _developed(paths, 16)
    resp = np.maximum(np.arange(65536, dtype=np.float32), 0.5).reshape(-1, 1, 1).repeat(3, 2)
    return cv2.createMergeDebevec().process(frames, t, np.ascontiguousarray(resp))


def _cv_calibrated8(paths, t):
    frames = _developed(paths, 8)
    resp = cv2.createCalibrateDebevec().process(frames, t)
    return cv2.createMergeDebevec().process(frames, t, resp)


def _measurable(rad, sensor) -> np.ndarray:
    sat = (rad.max(-1) * float(TIMES[0]) * sensor.sensor.k_electrons / sensor.sensor.full_well_e >= 1)
    m = ~cv2.dilate(sat.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    m[:4] = m[-4:] = False
    m[:, :4] = m[:, -4:] = False
    return m


def _log_lum_rms(est, rad, mask, scaled: bool) -> float:
    d = np.log10(est[mask] @ LUMA) - np.log10(rad[mask] @ LUMA)
    if scaled:
        d = d - d.mean()
    return float(np.sqrt(np.mean(d * d)))


def run(quick: bool = False) -> list[dict]:
    """Rows for ``lightrig bench`` (stage ``raw_merge``): time and error, lightrig against rawpy + OpenCV."""
    try:
        from .common import row
    except ImportError:
        from benchmarks.common import row
    try:
        import rawpy  # noqa: F401
        import tifffile  # noqa: F401
    except ImportError:
        return []
    from processing.hdr.raw import NoiseModel, merge_raw

    h, w = (120, 160) if quick else (1080, 1920)
    runs = 3 if quick else 5
    t = np.array([float(x) for x in TIMES], np.float32)
    with tempfile.TemporaryDirectory(prefix="lightrig-raw-bench-") as tmp:
        rad, paths, sensor = _bracket(Path(tmp), h, w, 0)
        noise = NoiseModel(*sensor.noise)
        secs = [float(x) for x in TIMES]
        rpu = sensor.sensor.radiance_per_unit  # full-scale units per second -> the scene's radiance

        def ours(demosaic):
            return lambda: merge_raw(paths, secs, noise=noise, demosaic=demosaic).radiance * rpu

        fns = {
            ("lightrig RAW merge (mosaic, bilinear)", None): ours("bilinear"),
            ("lightrig RAW merge (mosaic, Malvar-He-Cutler)", None): ours("mhc"),
            ("rawpy 16-bit linear + cv2.MergeDebevec", "rawpy + OpenCV"): lambda: _cv_linear16(paths, t),
            ("rawpy 8-bit + cv2.CalibrateDebevec + MergeDebevec", "rawpy + OpenCV"): lambda: _cv_calibrated8(paths, t),
        }
        for f in fns.values():  # warm up (imports, caches)
            f()
        times = {k: [] for k in fns}
        ests = {}
        for _ in range(runs):  # interleaved, so a busy machine slows every side alike
            for k, f in fns.items():
                t0 = time.perf_counter()
                ests[k] = np.asarray(f(), np.float64)
                times[k].append(time.perf_counter() - t0)
    mask = _measurable(rad, sensor)
    for e in ests.values():
        mask &= np.isfinite(e).all(-1) & (e @ LUMA > 0)
    rows = []
    params = {"frames": len(TIMES), "size": f"{w}x{h}", "ev_step": 2, "pixels_compared": int(mask.sum())}
    for (name, peer), ts in times.items():
        extra = {} if peer else {"absolute_log10_rms": _log_lum_rms(ests[(name, peer)], rad, mask, scaled=False)}
        rows.append(row("raw_merge", name, params, statistics.median(ts), _log_lum_rms(ests[(name, peer)], rad, mask, True),
                        "log10_luminance_rms_after_scale", peer=peer, **extra))
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a small bracket, fewer runs")
    args = ap.parse_args(argv)
    for r in run(args.quick):
        extra = f", absolute {r['absolute_log10_rms']:.4f}" if "absolute_log10_rms" in r else ""
        print(f"{r['method']:55s} {r['seconds'] * 1e3:9.1f} ms  error {r['error']:.4f}{extra}  {r['params']}")


if __name__ == "__main__":
    from .common import run_main

    sys.exit(run_main(main))
