"""Change detection: is a new probe's lighting the same as the last published one, within tolerance?

Two cheap signatures, available right after light extraction and SH projection, are compared with
those of the last products published in full:

* the SH9 irradiance (E/pi). The basis is orthonormal, so the relative L2 difference of the two
  irradiance functions over the sphere is the Frobenius norm of the coefficient difference over
  that of the reference (all three channels together);
* the main lights (those carrying at least ``MAIN_SHARE`` of the brightest light's irradiance, on
  either side): each must find a light on the other side within ``light_angle_deg`` whose
  irradiance luminance differs by at most ``light_rel`` of the larger of the two.

Below every tolerance the take is not processed further (see ``processing.daemon``).
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from processing.bake.plan import ChangeTolerance
from processing.sphere import sh
from processing.sphere.colour import LUMA

MAIN_SHARE = 0.1


@dataclass
class Signature:
    """What change detection compares: unwindowed SH9 E/pi (9, 3) and lights as (direction, RGB irradiance)."""

    sh_irradiance_over_pi: np.ndarray
    lights: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)
    take: str = ""

    @classmethod
    def from_lights(cls, sh_irr: np.ndarray, lights, take: str = "") -> Signature:
        """From ``processing.bake.lights.Light`` objects."""
        return cls(np.asarray(sh_irr, dtype=np.float64),
                   [(np.asarray(L.direction, float), np.asarray(L.irradiance, float)) for L in lights], take)

    @classmethod
    def from_products_dir(cls, path: str | Path) -> Signature | None:
        """From a published products directory (``sh.json``, ``lights.json``); None if unreadable."""
        root = Path(path)
        try:
            sh_doc = json.loads((root / "sh.json").read_text(encoding="utf-8"))
            # From the radiance coefficients: the stored irradiance may be windowed, the signature is not.
            irr = sh.irradiance_over_pi(np.asarray(sh_doc["radiance"], dtype=np.float64))
            light_doc = json.loads((root / "lights.json").read_text(encoding="utf-8"))
            lights = [(np.asarray(L["direction"], float), np.asarray(L["irradiance"], float))
                      for L in light_doc.get("lights", [])]
        except (OSError, ValueError, KeyError, TypeError):
            return None
        if irr.shape != (9, 3) or not np.isfinite(irr).all():
            return None
        if any(d.shape != (3,) or e.shape != (3,) or not (np.isfinite(d).all() and np.isfinite(e).all()) for d, e in lights):
            return None
        return cls(irr, lights, root.name)


@dataclass
class Comparison:
    """The outcome: ``changed`` and the measured differences (angles in degrees)."""

    changed: bool
    sh_rel: float
    light_angle_deg: float
    light_rel: float
    reason: str

    def to_json(self) -> dict:
        return {"changed": self.changed, "sh_rel": round(self.sh_rel, 6), "light_angle_deg": round(self.light_angle_deg, 4),
                "light_rel": round(self.light_rel, 6), "reason": self.reason}


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    na, nb = float(np.linalg.norm(a)), float(np.linalg.norm(b))
    if na <= 0 or nb <= 0:
        return 180.0
    return math.degrees(math.acos(float(np.clip(a @ b / (na * nb), -1.0, 1.0))))


def _match(src: list, dst: list) -> tuple[float, float, str]:
    """Worst (angle, relative luminance) over src's main lights matched to their nearest in dst."""
    lum = [float(e @ LUMA) for _, e in src]
    top = max(lum + [float(e @ LUMA) for _, e in dst] + [0.0])
    worst_a, worst_r, why = 0.0, 0.0, ""
    for (d, _), l in zip(src, lum):
        if top <= 0 or l < MAIN_SHARE * top:
            continue
        if not dst:
            return 180.0, 1.0, "a main light appeared or disappeared"
        angles = [_angle_deg(d, d2) for d2, _ in dst]
        j = int(np.argmin(angles))
        l2 = float(dst[j][1] @ LUMA)
        rel = abs(l - l2) / max(l, l2, 1e-300)
        worst_a, worst_r = max(worst_a, angles[j]), max(worst_r, rel)
    return worst_a, worst_r, why


def compare(ref: Signature | None, new: Signature, tol: ChangeTolerance) -> Comparison:
    """Compare ``new`` with the reference; ``changed`` is True when there is no reference."""
    if ref is None:
        return Comparison(True, math.inf, math.inf, math.inf, "no earlier products to compare with")
    a, b = ref.sh_irradiance_over_pi, new.sh_irradiance_over_pi
    den = float(np.linalg.norm(a))
    diff = float(np.linalg.norm(b - a))
    sh_rel = diff / den if den > 0 else (0.0 if diff == 0 else math.inf)
    a1, r1, w1 = _match(new.lights, ref.lights)
    a2, r2, w2 = _match(ref.lights, new.lights)
    ang, rel = max(a1, a2), max(r1, r2)
    reasons = []
    if sh_rel > tol.sh_rel:
        reasons.append(f"SH irradiance differs by {100 * sh_rel:.3g}% (tolerance {100 * tol.sh_rel:.3g}%)")
    if w1 or w2:
        reasons.append(w1 or w2)
    elif ang > tol.light_angle_deg:
        reasons.append(f"a main light moved {ang:.3g} deg (tolerance {tol.light_angle_deg:.3g})")
    if rel > tol.light_rel and not (w1 or w2):
        reasons.append(f"a main light's irradiance changed by {100 * rel:.3g}% (tolerance {100 * tol.light_rel:.3g}%)")
    if reasons:
        return Comparison(True, sh_rel, ang, rel, "; ".join(reasons))
    return Comparison(False, sh_rel, ang, rel, f"within tolerance of {ref.take or 'the last products'}")
