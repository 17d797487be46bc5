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
    from processing.sphere import equirect

    d = equirect.directions(h)
    env = np.where(d[..., 1:2] > 0, np.asarray(sky, float), np.asarray(ground, float))
    c = np.asarray(direction, float)
    c = c / np.linalg.norm(c)
    inside = d @ c >= np.cos(np.radians(radius_deg))
    env = env + inside[..., None] * np.asarray(radiance, float)
    return env.astype(np.float32), inside


from processing.bake.reference import fibonacci_sphere as fibonacci  # noqa: E402, F401 (re-exported to the tests)
from processing.bake.reference import ggx_prefilter as brute_ggx  # noqa: E402, F401 (re-exported to the tests)
from processing.bake.reference import irradiance as brute_irradiance  # noqa: E402, F401 (re-exported to the tests)
from processing.bake.reference import rel_rms  # noqa: E402, F401 (re-exported to the tests)
