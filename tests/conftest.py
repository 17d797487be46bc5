import os
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("PYTHONHASHSEED", "0")

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
DATA = SHARED / "data"


@pytest.fixture
def shared_data() -> Path:
    if not (DATA / "probes").is_dir():
        pytest.skip(f"real data not found at {DATA} (it lives in ../shared/data beside the checkout)")
    return DATA


def disc_env(h: int, direction, radius_deg: float, radiance, sky=(0.5, 0.6, 0.8), ground=(0.2, 0.15, 0.1)):
    """A sky/ground map with a uniform disc: an analytic test world independent of the simulator."""
    from processing import equirect

    d = equirect.directions(h)
    env = np.where(d[..., 1:2] > 0, np.asarray(sky, float), np.asarray(ground, float))
    c = np.asarray(direction, float)
    c = c / np.linalg.norm(c)
    inside = d @ c >= np.cos(np.radians(radius_deg))
    env = env + inside[..., None] * np.asarray(radiance, float)
    return env.astype(np.float32), inside


def brute_irradiance(env: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """E(n) by summing every pixel: the definition, no shortcuts."""
    from processing import equirect

    h, w = env.shape[:2]
    d = equirect.directions(h, w).reshape(-1, 3)
    L = env.reshape(-1, 3).astype(np.float64) * equirect.solid_angle(h, w).reshape(-1, 1)
    return np.maximum(normals @ d.T, 0.0) @ L


def brute_ggx(env: np.ndarray, dirs: np.ndarray, roughness: float) -> np.ndarray:
    from processing import equirect

    h, w = env.shape[:2]
    d = equirect.directions(h, w).reshape(-1, 3)
    sa = equirect.solid_angle(h, w).reshape(-1)
    a2 = max(roughness, 1e-3) ** 4
    hv = dirs[:, None, :] + d[None, :, :]
    hv /= np.linalg.norm(hv, axis=-1, keepdims=True) + 1e-12
    nh = np.einsum("ij,ikj->ik", dirs, hv)
    D = a2 / (np.pi * ((nh * nh) * (a2 - 1) + 1) ** 2)
    wgt = D * np.maximum(dirs @ d.T, 0) * sa[None, :]
    return (wgt @ env.reshape(-1, 3)) / wgt.sum(axis=1, keepdims=True)


def fibonacci(n: int) -> np.ndarray:
    i = np.arange(n) + 0.5
    y = 1 - 2 * i / n
    r = np.sqrt(1 - y * y)
    phi = i * np.pi * (3 - np.sqrt(5))
    return np.stack([r * np.cos(phi), y, r * np.sin(phi)], axis=-1)


def rel_rms(est, ref):
    w = np.array([0.2126, 0.7152, 0.0722])
    e, r = est @ w, ref @ w
    return float(np.sqrt(np.mean((e - r) ** 2)) / np.mean(np.abs(r)))
