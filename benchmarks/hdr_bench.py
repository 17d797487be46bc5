"""HDR benchmark: lightrig's calibration and merge beside OpenCV's photo module, in the same run.

    .venv/bin/python benchmarks/hdr_bench.py [--quick] [--runs N]

1. Speed: merging 5 x 1920x1080 8-bit frames with a given response, lightrig ``merge.merge``
   against ``cv2.MergeDebevec`` and ``cv2.MergeRobertson`` (medians, interleaved runs).
2. Accuracy: brackets from the simulator's camera (``sim.sensor.SensorModel``: an S-curve response
   with a toe, shot and read noise) that neither side is told; log-radiance RMS error after the
   best global scale, over pixels some frame sees unclipped; lightrig calibrate + merge against
   ``CalibrateDebevec`` + ``MergeDebevec`` / ``MergeRobertson``. Several seeds, medians.
3. Clipped pixels: a sun clipped in every frame, merged value over the physical bound (saturation
   over the shortest exposure), after the same global scale.
4. Memorial Church (../shared/data/memorial, 16 exposures): run time beside OpenCV's, monotonic
   response, finite output; and the 5 longest exposures alone, whose clipped windows should stay
   at or above their bound instead of collapsing.
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import cv2  # noqa: E402

from processing import debevec1997, merge, response  # noqa: E402
from sim.sensor import Response, SensorModel  # noqa: E402

S_CURVE = Response("filmic", gamma=2.2, contrast=1.5)  # an S-curve with a toe


def scene(h: int, w: int, seed: int, lo: float = 2.0, hi: float = 5000.0, sun: bool = True) -> np.ndarray:
    """Smooth log-uniform radiance blobs with a tint, and optionally a small sun at 1e7."""
    rng = np.random.default_rng(seed)
    sh, sw = max(8, h // 8), max(8, w // 8)
    yy, xx = np.mgrid[0:sh, 0:sw] / max(sh, sw)
    f = np.zeros((sh, sw))
    for _ in range(14):
        cx, cy, s = rng.uniform(0, 1), rng.uniform(0, 1), rng.uniform(0.04, 0.3)
        f += rng.normal() * np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * s * s))
    f = cv2.resize(((f - f.min()) / np.ptp(f)).astype(np.float32), (w, h), interpolation=cv2.INTER_CUBIC)
    f = np.clip(f, 0, 1).astype(np.float64)
    base = np.exp(np.log(lo) + f * np.log(hi / lo))
    x = np.linspace(0, 1, w)[None, :]
    tint = np.stack([np.exp(0.3 * np.sin(7 * x + k)) * np.ones((h, 1)) for k in range(3)], -1)
    L = base[..., None] * tint
    if sun:
        r = max(2, h // 60)
        L[h // 5:h // 5 + r, w // 3:w // 3 + r] = 1e7
    return L


def bracket(L, sensor, us, seed):
    rng = np.random.default_rng(seed)
    rate = sensor.electron_rate(L)
    return [sensor.expose(None, t, 1.0, rng, rate=rate) for t in us]


def median_ms(fn, runs):
    out = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        out.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(out)


def cv_response(inv):
    """OpenCV wants a 256x1x3 linear response (BGR order irrelevant: we feed RGB throughout)."""
    r = np.maximum(np.asarray(inv, np.float64).T, 1e-6)  # its log must exist at code 0
    return np.ascontiguousarray(r.reshape(256, 1, 3), dtype=np.float32)


def log_rms(est, truth, mask):
    """RMS of log(est / truth) over mask after the best global scale (the mean log ratio)."""
    good = mask & np.isfinite(est) & (est > 0)
    d = np.log(est[good]) - np.log(truth[good])
    return float(np.sqrt(np.mean((d - d.mean()) ** 2))), float(np.exp(d.mean())), float(good.mean() / max(mask.mean(), 1e-12))


def speed(runs):
    print("== 1. merge speed, 5 x 1920x1080 8-bit, response given (OpenCV threads: %d, CPUs: %d)" % (
        cv2.getNumThreads(), os.cpu_count()))
    s = SensorModel(response=S_CURVE)
    us = [100, 400, 1600, 6400, 25600]
    frames = bracket(scene(1080, 1920, 0), s, us, 1)
    t = np.array(us, np.float64) * 1e-6
    inv = s.inverse_table()
    cvr = cv_response(inv)
    md, mr = cv2.createMergeDebevec(), cv2.createMergeRobertson()
    tt = t.astype(np.float32)
    fns = {
        "lightrig merge": lambda: merge.merge(frames, t, inverse=inv),
        "cv2.MergeDebevec": lambda: md.process(frames, tt, cvr),
        "cv2.MergeRobertson": lambda: mr.process(frames, tt, cvr),
    }
    res = {k: [] for k in fns}
    for _ in range(runs):  # interleaved so a busy machine slows every side alike
        for k, f in fns.items():
            res[k].append(median_ms(f, 1))
    med = {k: statistics.median(v) for k, v in res.items()}
    for k, v in med.items():
        print(f"  {k:22s} {v:8.1f} ms")
    print(f"  speed-up vs MergeDebevec   {med['cv2.MergeDebevec'] / med['lightrig merge']:.1f}x (target >= 5x)")
    print(f"  speed-up vs MergeRobertson {med['cv2.MergeRobertson'] / med['lightrig merge']:.1f}x")
    cal = {"lightrig calibrate": lambda: debevec1997.calibrate(frames, t),
           "cv2.CalibrateDebevec": lambda: cv2.createCalibrateDebevec().process(frames, tt)}
    for k, f in cal.items():
        print(f"  {k:22s} {median_ms(f, max(1, runs // 2)):8.1f} ms")


def accuracy(seeds, size):
    h, w = size
    print(f"== 2-3. accuracy, {w}x{h}, S-curve with a toe (filmic gamma 2.2 contrast 1.5) the merge is not told, "
          f"shot + read noise, seeds {list(seeds)}")
    s = SensorModel(response=S_CURVE)
    for name, us in (("5 frames, 2 EV apart", [40, 160, 640, 2560, 10240]),
                     ("9 frames, 1 EV apart", [40 * 2 ** i for i in range(9)])):
        rows = {"lightrig calibrate+merge": [], "cv Debevec calib+merge": [], "cv Debevec calib+Robertson": [],
                "lightrig merge, true response": []}
        bounds = {"lightrig calibrate+merge": [], "cv Debevec calib+merge": [], "cv Debevec calib+Robertson": []}
        for seed in seeds:
            L = scene(h, w, seed)
            frames = bracket(L, s, us, seed + 100)
            t = np.array(us, np.float64) * 1e-6
            lin = L / s.radiance_per_unit  # normalised linear value at 1 s
            seen = np.zeros(L.shape, bool)
            for ti in t:  # ground truth: some frame holds the pixel well inside its range
                x = lin * ti
                seen |= (x > 2e-3) & (x < 0.9)
            sun = (lin * t.min() > 1.0).any(axis=2)
            physical = s.radiance_per_unit / t.min()  # the saturation level over the shortest exposure
            spec = debevec1997.calibrate(frames, t)
            ours = merge.merge(frames, t, inverse=response.inverse_table(spec)).radiance
            tt = t.astype(np.float32)
            cresp = cv2.createCalibrateDebevec().process(frames, tt)
            cvd = cv2.createMergeDebevec().process(frames, tt, cresp)
            cvr = cv2.createMergeRobertson().process(frames, tt, cresp)
            true = merge.merge(frames, t, inverse=s.inverse_table(), radiance_per_unit=s.radiance_per_unit).radiance
            for k, est in (("lightrig calibrate+merge", ours), ("cv Debevec calib+merge", cvd),
                           ("cv Debevec calib+Robertson", cvr), ("lightrig merge, true response", true)):
                err, scale, cover = log_rms(est, L, seen)
                rows[k].append(err)
                if k in bounds and sun.any():
                    vals = est[sun] / scale  # in scene units after the best global scale
                    bounds[k].append(float(np.median(vals / physical)))
        print(f"  {name}:")
        for k, v in rows.items():
            print(f"    {k:32s} log RMS {statistics.median(v):.4f}   (per seed {', '.join(f'{x:.4f}' for x in v)})")
        ratio = statistics.median(rows["lightrig calibrate+merge"]) / statistics.median(rows["cv Debevec calib+merge"])
        print(f"    ratio lightrig / OpenCV Debevec: {ratio:.2f} (target <= 0.5; absolute target <= 0.05)")
        for k, v in bounds.items():
            if v:
                print(f"    sun clipped in every frame, {k:28s} {statistics.median(v):.3f} x physical bound (target >= 0.95)")


def memorial(runs):
    d = ROOT.parent / "shared" / "data" / "memorial"
    if not d.is_dir():
        print(f"== 4. Memorial Church: skipped ({d} not found)")
        return
    files = sorted(d.glob("memorial*.png"))
    times = []
    for line in (d / "shutter_times.txt").read_text().split():
        num, _, den = line.partition("/")
        times.append(float(num) / float(den or 1))
    frames = [np.ascontiguousarray(cv2.imread(str(f), cv2.IMREAD_COLOR)[..., ::-1]) for f in files]
    t = np.array(times)
    tt = t.astype(np.float32)
    h, w = frames[0].shape[:2]
    print(f"== 4. Memorial Church, {len(frames)} exposures {w}x{h}, {times[0]:g} s .. {times[-1]:g} s")
    box = {}

    def ours():
        box["spec"] = debevec1997.calibrate(frames, t)
        box["m"] = merge.merge(frames, t, inverse=response.inverse_table(box["spec"]))

    def theirs():
        box["cresp"] = cv2.createCalibrateDebevec().process(frames, tt)
        box["cv"] = cv2.createMergeDebevec().process(frames, tt, box["cresp"])

    a, b = median_ms(ours, runs), median_ms(theirs, runs)
    inv = response.inverse_table(box["spec"])
    m = box["m"]
    cr = box["cresp"].reshape(256, 3).T
    print(f"  lightrig calibrate+merge {a:8.1f} ms   cv2 CalibrateDebevec+MergeDebevec {b:8.1f} ms   ratio {b / a:.2f}")
    print(f"  lightrig: monotonic {response.is_monotonic(inv, strict=True)}, finite {bool(np.isfinite(m.radiance).all())}, "
          f"frames used {len(m.meta['frames_used'])}/16, warnings {len(box['spec']['warnings']) + len(m.warnings)}")
    print(f"  OpenCV:   monotonic {response.is_monotonic(cr)}, finite {bool(np.isfinite(box['cv']).all())}")
    # the 5 longest exposures alone clip the windows everywhere
    longest = np.argsort(t)[-5:]
    f5 = [frames[i] for i in longest]
    m5 = merge.merge(f5, t[longest], inverse=inv, on_mismatch="warn")
    cv5 = cv2.createMergeDebevec().process(f5, t[longest].astype(np.float32), box["cresp"])
    clip = m5.clipped & ~m.clipped
    if clip.any():
        ours_ratio = float(np.median((m5.radiance[clip] / m.radiance[clip])))
        cv_ratio = float(np.median((cv5[clip] / np.maximum(box["cv"][clip], 1e-30))))
        print(f"  5 longest only, {int(clip.sum())} pixels clipped in all 5: lightrig {ours_ratio:.3f} x its 16-frame value "
              f"(a lower bound: <= 1 expected, never near 0), OpenCV {cv_ratio:.3f} x")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer runs and seeds")
    ap.add_argument("--runs", type=int, default=7)
    args = ap.parse_args(argv)
    runs = 3 if args.quick else args.runs
    print(f"machine: {os.cpu_count()} CPUs, OpenCV {cv2.__version__}, numpy {np.__version__}")
    speed(runs)
    accuracy(range(2 if args.quick else 5), (480, 640))
    memorial(max(1, runs // 2))


if __name__ == "__main__":
    main()
