"""HDR benchmark: lightrig's calibration and merge beside OpenCV's photo module, in the same run.

    .venv/bin/python benchmarks/hdr_bench.py [--quick] [--runs N]

1. Speed: merging 5 x 1920x1080 8-bit frames with a given response, lightrig ``merge.merge``
   against ``cv2.MergeDebevec`` and ``cv2.MergeRobertson`` (medians, interleaved runs).
2. Accuracy: brackets from the simulator's camera (``sim.sensor.SensorModel``: an S-curve response
   with a toe, shot and read noise) that neither side is told, in four layouts (5 x 2 EV,
   7 x 1.5 EV, 9 x 1 EV, 3 x 3 EV, all ending at the same longest exposure); log-radiance RMS error
   after each method's own best global scale, over the same pixels for every method (some frame
   holds them well inside its range, and every method gives them a positive finite value);
   lightrig calibrate + merge against ``CalibrateDebevec`` + ``MergeDebevec`` / ``MergeRobertson``.
   Beside them: lightrig's merge told the true response, and the noise floor of the frames (the
   Cramer-Rao bound of the unclipped samples under the simulator's shot + read + quantisation
   noise), which no merge of these frames beats on average. Several seeds, medians.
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

from processing.hdr import debevec1997, merge, response  # noqa: E402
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


def load() -> str:
    try:
        return "load average {:.2f} {:.2f} {:.2f}".format(*os.getloadavg())
    except OSError:
        return "load average unknown"


def speed(runs):
    print(f"== 1. merge speed, 5 x 1920x1080 8-bit, response given (OpenCV threads: {cv2.getNumThreads()}, "
          f"CPUs: {os.cpu_count()}, {load()})")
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
    for f in fns.values():  # warm up: thread pools, and the merge kernel's compile or disk-cache load
        f()
    res = {k: [] for k in fns}
    for _ in range(runs):  # interleaved so a busy machine slows every side alike
        for k, f in fns.items():
            res[k].append(median_ms(f, 1))
    med = {k: statistics.median(v) for k, v in res.items()}
    for k, v in med.items():
        print(f"  {k:22s} {v:8.1f} ms")
    print(f"  speed-up vs MergeDebevec   {med['cv2.MergeDebevec'] / med['lightrig merge']:.1f}x (target >= 5x)")
    print(f"  speed-up vs MergeRobertson {med['cv2.MergeRobertson'] / med['lightrig merge']:.1f}x")
    ratios = sorted(d / o for d, o in zip(res["cv2.MergeDebevec"], res["lightrig merge"]))
    print(f"  per-round speed-up vs MergeDebevec: min {ratios[0]:.1f}x, max {ratios[-1]:.1f}x ({len(ratios)} rounds, {load()})")
    cal = {"lightrig calibrate": lambda: debevec1997.calibrate(frames, t),
           "cv2.CalibrateDebevec": lambda: cv2.createCalibrateDebevec().process(frames, tt)}
    for k, f in cal.items():
        print(f"  {k:22s} {median_ms(f, max(1, runs // 2)):8.1f} ms")


LAYOUTS = (  # name, exposures (integer microseconds), all ending at 10240 us
    ("5 frames, 2 EV apart", [10240 >> (2 * k) for k in range(4, -1, -1)]),
    ("7 frames, 1.5 EV apart", [round(10240 * 2 ** (-1.5 * k)) for k in range(6, -1, -1)]),
    ("9 frames, 1 EV apart", [10240 >> k for k in range(8, -1, -1)]),
    ("3 frames, 3 EV apart", [10240 >> (3 * k) for k in range(2, -1, -1)]),
)


def noise_floor(lin, frames, t, sensor, hi):
    """Per sample, the Cramer-Rao bound on the variance of ln(radiance) from the unclipped samples.

    A sample of frame i (code 1 .. hi) estimates the radiance as x_i / t_i with variance
    var(x_i) / t_i^2, var(x_i) = shot (x / full well) + read (read noise / full well)^2 +
    quantisation (dx/dcode)^2 / 12 through the true response (normalised linear units); the bound
    is 1 / (L^2 sum_i t_i^2 / var(x_i)). Censored samples (black or clipped) are left out: they tell
    little, so this is the floor of any merge that uses the measured samples, to within a few percent.
    """
    inv = sensor.inverse_table()
    step = np.gradient(inv, axis=1)  # dx per code
    qv = step ** 2 / 12.0
    fw, rn = sensor.full_well_e, sensor.read_noise_e
    ch = np.arange(3)[None, None, :]
    info = np.zeros(lin.shape)
    for f, ti in zip(frames, t):
        x = np.minimum(lin * ti, 1.0)
        use = (f >= 1) & (f <= hi)
        info += np.where(use, ti * ti / (x / fw + (rn / fw) ** 2 + qv[ch, f]), 0.0)
    return np.divide(1.0, info * lin * lin, out=np.full(lin.shape, np.inf), where=info > 0)


def log_rms_common(ests: dict, truth, mask):
    """log_rms of every estimate over the same pixels: the mask where all of them are positive and finite."""
    common = mask.copy()
    for e in ests.values():
        common &= np.isfinite(e) & (e > 0)
    return {k: log_rms(e, truth, common) for k, e in ests.items()}, common


def accuracy(seeds, size):
    h, w = size
    print(f"== 2-3. accuracy, {w}x{h}, S-curve with a toe (filmic gamma 2.2 contrast 1.5) the merge is not told, "
          f"shot + read noise, seeds {list(seeds)}")
    s = SensorModel(response=S_CURVE)
    hi = 255 - 3  # the merge's default usable range
    summary = []
    for name, us in LAYOUTS:
        keys = ("lightrig calibrate+merge", "cv Debevec calib+merge", "cv Debevec calib+Robertson",
                "lightrig merge, true response")
        rows = {k: [] for k in keys}
        floor = []
        covers = []
        bounds = {k: [] for k in keys[:3]}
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
            ests = dict(zip(keys, (ours, cvd, cvr, true)))
            errs, common = log_rms_common(ests, L, seen)
            covers.append(common.sum() / max(seen.sum(), 1))
            for k, (err, scale, _) in errs.items():
                rows[k].append(err)
                if k in bounds and sun.any():
                    vals = ests[k][sun] / scale  # in scene units after the best global scale
                    bounds[k].append(float(np.median(vals / physical)))
            var = noise_floor(lin, frames, t, s, hi)[common]
            floor.append(float(np.sqrt(np.mean(var[np.isfinite(var)]))))
        print(f"  {name} ({', '.join(map(str, us))} us; {100 * min(covers):.1f}% of the seen samples are valid "
              "for every method and are the ones compared):")
        for k, v in rows.items():
            print(f"    {k:32s} log RMS {statistics.median(v):.4f}   (per seed {', '.join(f'{x:.4f}' for x in v)})")
        print(f"    {'noise floor of the frames':32s} log RMS {statistics.median(floor):.4f}   "
              f"(per seed {', '.join(f'{x:.4f}' for x in floor)})")
        cvm = statistics.median(rows["cv Debevec calib+merge"])
        ratio = statistics.median(rows["lightrig calibrate+merge"]) / cvm
        best = statistics.median(floor) / cvm
        print(f"    ratio lightrig / OpenCV Debevec: {ratio:.2f} (target <= 0.5; absolute target <= 0.05); "
              f"the noise floor / OpenCV Debevec: {best:.2f} (no merge of these frames gets below it)")
        for k, v in bounds.items():
            if v:
                print(f"    sun clipped in every frame, {k:28s} {statistics.median(v):.3f} x physical bound (target >= 0.95)")
        summary.append((name, statistics.median(rows["lightrig calibrate+merge"]), cvm, ratio, best))
    print("  summary: layout, lightrig, OpenCV Debevec, ratio, floor / OpenCV")
    for name, a, b, r, f in summary:
        print(f"    {name:24s} {a:.4f}  {b:.4f}  {r:.2f}  {f:.2f}")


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
        ours_ratio = float(np.median(m5.radiance[clip] / m.radiance[clip]))
        cv_ratio = float(np.median(cv5[clip] / np.maximum(box["cv"][clip], 1e-30)))
        print(f"  5 longest only, {int(clip.sum())} pixels clipped in all 5: lightrig {ours_ratio:.3f} x its 16-frame value "
              f"(a lower bound: <= 1 expected, never near 0), OpenCV {cv_ratio:.3f} x")


def _hat_merge(frames, t, inv):
    """The naive baseline: Debevec-Malik's hat-weighted mean of log radiance (true response given)."""
    num = np.zeros(frames[0].shape)
    den = np.zeros(frames[0].shape)
    for f, ti in zip(frames, t):
        w = np.minimum(f, 255 - f).astype(np.float64)
        x = np.stack([inv[c][f[..., c]] for c in range(3)], axis=-1)
        num += w * np.log(np.maximum(x, 1e-12) / ti)
        den += w
    return np.exp(np.divide(num, den, out=np.zeros_like(num), where=den > 0))


def run(quick: bool = False) -> list[dict]:
    """Rows for ``lightrig bench`` (stage ``merge``): run time and log-radiance error, with peers."""
    try:
        from .common import row
    except ImportError:
        from benchmarks.common import row

    rows = []
    s = SensorModel(response=S_CURVE)
    h, w = (270, 480) if quick else (1080, 1920)
    us = [100, 400, 1600, 6400, 25600]
    L = scene(h, w, 0)
    frames = bracket(L, s, us, 1)
    t = np.array(us, np.float64) * 1e-6
    inv = s.inverse_table()
    cvr = cv_response(inv)
    tt = t.astype(np.float32)
    lin = L / s.radiance_per_unit
    seen = np.zeros(L.shape, bool)
    for ti in t:
        seen |= (lin * ti > 2e-3) & (lin * ti < 0.9)
    md, mr = cv2.createMergeDebevec(), cv2.createMergeRobertson()
    fns = {
        ("lightrig ML merge", None): lambda: merge.merge(frames, t, inverse=inv).radiance,
        ("hat-weighted merge (Debevec-Malik)", "naive baseline"): lambda: _hat_merge(frames, t, inv),
        ("cv2.MergeDebevec", "OpenCV"): lambda: md.process(frames, tt, cvr),
        ("cv2.MergeRobertson", "OpenCV"): lambda: mr.process(frames, tt, cvr),
    }
    runs = 3 if quick else 7
    for f in fns.values():  # warm up (the merge kernel's compile or cache load is not a merge)
        f()
    times = {k: [] for k in fns}
    ests = {}
    for _ in range(runs):  # interleaved so a busy machine slows every side alike
        for k, f in fns.items():
            t0 = time.perf_counter()
            ests[k] = f()
            times[k].append(time.perf_counter() - t0)
    errs, _ = log_rms_common({k: np.asarray(v, np.float64) for k, v in ests.items()}, L, seen)
    for (name, peer), ts in times.items():
        rows.append(row("merge", name + " (response given)", {"frames": 5, "size": f"{w}x{h}"}, statistics.median(ts),
                        errs[(name, peer)][0], "log_rms_after_scale", peer=peer))
    # Scaling with the bracket count: merge time against frames, 1 EV apart, with the fitted exponent.
    counts = (3, 5) if quick else (3, 5, 7, 9, 12)
    tc = []
    for n in counts:
        cus = [int(100 * 2 ** k) for k in range(n)]
        fr = bracket(L, s, cus, 2)
        tn = np.array(cus, np.float64) * 1e-6
        merge.merge(fr, tn, inverse=inv)  # warm up
        ts = []
        for _ in range(runs):
            t0 = time.perf_counter()
            merge.merge(fr, tn, inverse=inv)
            ts.append(time.perf_counter() - t0)
        tc.append(statistics.median(ts))
        rows.append(row("merge", "lightrig ML merge vs bracket count", {"frames": n, "size": f"{w}x{h}"}, tc[-1], None, None))
    slope = float(np.polyfit(np.log(counts), np.log(tc), 1)[0])
    rows.append(row("merge", "merge time vs bracket count: fitted exponent", {"counts": list(counts)}, 0.0, None, None,
                    exponent=slope))
    layouts = LAYOUTS[:1] if quick else LAYOUTS
    size = (120, 160) if quick else (480, 640)
    for lname, lus in layouts:
        L2 = scene(*size, 3)
        fr = bracket(L2, s, lus, 7)
        t2 = np.array(lus, np.float64) * 1e-6
        m2 = np.zeros(L2.shape, bool)
        for ti in t2:
            m2 |= (L2 / s.radiance_per_unit * ti > 2e-3) & (L2 / s.radiance_per_unit * ti < 0.9)
        t0 = time.perf_counter()
        ours = merge.merge(fr, t2, inverse=response.inverse_table(debevec1997.calibrate(fr, t2))).radiance
        t_ours = time.perf_counter() - t0
        t0 = time.perf_counter()
        cresp = cv2.createCalibrateDebevec().process(fr, t2.astype(np.float32))
        cvd = cv2.createMergeDebevec().process(fr, t2.astype(np.float32), cresp)
        t_cv = time.perf_counter() - t0
        e, _ = log_rms_common({"ours": ours.astype(np.float64), "cv": cvd.astype(np.float64)}, L2, m2)
        rows.append(row("merge", "lightrig calibrate + ML merge (response unknown)", {"layout": lname}, t_ours,
                        e["ours"][0], "log_rms_after_scale"))
        rows.append(row("merge", "cv2.CalibrateDebevec + MergeDebevec", {"layout": lname}, t_cv, e["cv"][0],
                        "log_rms_after_scale", peer="OpenCV"))
    return rows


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
    from .common import run_main

    sys.exit(run_main(main))
