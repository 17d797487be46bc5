"""The products directory on disk (see docs/products.md): ``maps.json`` and the files it names.

``ProductsWriter`` writes a ``processing.bake.baker.Products`` value into a temporary directory
as its pieces become ready and publishes it whole by one rename; ``write_products`` is the
one-shot form.
"""
from __future__ import annotations

import os
import shutil
import time
from pathlib import Path

import numpy as np

from processing.bake.baker import Products
from processing.errors import InputError
from processing.formats.atomic import publish_dir, temp_dir_beside
from processing.formats.image_files import HALF_MAX, write_exr, write_jpeg
from processing.formats.jsonio import write_json
from processing.sphere import sh

PRODUCTS_FORMAT = "lightrig-products"


PRODUCTS_VERSION = 1


def _level_name(r: float) -> str:
    return f"specular_r{int(round(r * 1000)):04d}.exr"


def products_manifest(p: Products) -> dict:
    ex = p.extraction
    return {
        "format": PRODUCTS_FORMAT,
        "version": PRODUCTS_VERSION,
        "conventions": {
            "world": "right-handed, +Y up, -Z forward",
            "equirect": "u = 0.5 + atan2(x, -z) / 2pi, v = acos(y) / pi, v = 0 top row, pixel centres at (i + 0.5) / N",
            "radiance": "scene-linear",
            "irradiance": "E / pi (outgoing radiance of a white Lambertian)",
            "specular": "GGX split-sum prefilter, alpha = roughness^2, N = V = R",
            "sh": "real orthonormal basis on world x, y, z; order Y00 Y1-1 Y10 Y11 Y2-2 Y2-1 Y20 Y21 Y22",
        },
        "radiance": "radiance.exr",
        "irradiance": "irradiance.exr",
        "specular": [{"roughness": r, "file": _level_name(r), "height": int(img.shape[0])} for r, img in p.specular],
        **({"dfg": "dfg.exr"} if p.dfg is not None else {}),
        "sh": "sh.json",
        "lights": "lights.json",
        "preview": "preview.jpg",
        "skipped": p.skipped,
        "repairs": list(p.env.repairs),
        "unobserved_solid_angle_sr": float(4 * np.pi - p.env.observed_solid_angle()),
        "clipped_pixels": np.count_nonzero(p.env.clipped),
        "light_threshold": float(ex.threshold),
        "timings_s": {k: round(v, 6) for k, v in p.timings_s.items()},
        **p.meta,
    }


def _link_or_copy(src: Path, dst: Path) -> None:
    try:
        os.link(src, dst)
    except OSError:  # a filesystem without hard links
        shutil.copyfile(src, dst)


def _io_pool():
    """Two threads for the writer's background work (maps, preview): numpy, OpenCV and OpenEXR
    release the GIL for their large work, so it overlaps the computation on the caller's thread."""
    from processing.threads import pool

    return pool("write", 2)


class ProductsWriter:
    """A products directory written as its pieces become ready, published whole (renamed) at the end.

    ``write_map`` and ``start_preview`` hand work to background threads at once (the daemon writes
    the radiance map and composes the preview's first row while the other maps are baked);
    ``finish`` writes the rest, waits for everything, and publishes (or, failing, removes the
    temporary directory); ``abort`` removes it without publishing. An existing ``out`` is refused
    unless ``overwrite``; even then it is replaced only once the new directory is complete.
    """

    def __init__(self, out: str | os.PathLike, overwrite: bool = False):
        out = Path(out)
        if out.exists() and not overwrite:
            raise InputError(f"{out} already exists (choose another --out, or pass --overwrite)")
        if out.exists() and not (out / "maps.json").is_file():
            raise InputError(f"{out} exists and is not a lightrig products directory; refusing to replace it")
        out.parent.mkdir(parents=True, exist_ok=True)
        self.out = out
        self.tmp = temp_dir_beside(out)
        self._maps: dict[str, tuple[int, object]] = {}  # file name -> (id of the array, future)
        self._row = None
        self._env = None  # (id of the radiance map, future of its preview tile)

    def write_map(self, name: str, img: np.ndarray, half: bool = False, compression: str = "zip") -> None:
        """Start writing ``img`` as ``name`` (EXR) in the background."""
        fut = _io_pool().submit(write_exr, self.tmp / name, img, half=half, compression=compression)
        self._maps[name] = (id(img), fut)

    def start_preview(self, preview_inputs: dict, radiance: np.ndarray | None = None) -> None:
        """Start composing the preview's bracket row (and, given the final radiance map, its
        environment tile) in the background."""
        from processing.formats.preview import bracket_row, env_tile

        self._row = _io_pool().submit(bracket_row, preview_inputs)
        if radiance is not None:
            self._env = (id(radiance), _io_pool().submit(env_tile, radiance))

    def finish(self, p: Products) -> Path:
        from processing.formats.preview import contact_sheet

        tmp = self.tmp
        t0 = time.perf_counter()
        try:
            row = self._row.result() if self._row is not None else None
            env = self._env[1].result() if self._env is not None and self._env[0] == id(p.env.radiance) else None
            # The preview is composed here (many small steps, all needing the GIL: on another thread
            # they would queue behind this one's) and encoded on another thread (OpenCV lets go of
            # the GIL there) while the rest is written.
            sheet = contact_sheet(p, first_row=row, env=env)
            preview = _io_pool().submit(write_jpeg, tmp / "preview.jpg", sheet)
            half = bool(p.meta.get("half_float"))
            try:
                for name, img in [("radiance.exr", p.env.radiance), ("irradiance.exr", p.irradiance)] + \
                        [(_level_name(r), img) for r, img in p.specular]:
                    if half:
                        over = int(np.count_nonzero(np.asarray(img) > HALF_MAX))
                        if over:
                            p.env.repairs.append(f"{name}: {over} values above float16's 65504 clamped (half-float output)")
                    if img is p.env.radiance and name != "radiance.exr":  # the mirror level: the same map
                        self._wait("radiance.exr")
                        _link_or_copy(tmp / "radiance.exr", tmp / name)
                        continue
                    started = self._maps.get(name)
                    if started is not None and started[0] == id(img):
                        continue  # already being written
                    write_exr(tmp / name, img, half=half, compression=p.meta.get("exr_compression", "zip"))
                if p.dfg is not None:
                    write_exr(tmp / "dfg.exr", p.dfg)
                self._write_json(p)
                p.timings_s["write"] = time.perf_counter() - t0
                write_json(tmp / "maps.json", products_manifest(p))  # inside the temporary: not visible yet
            finally:
                preview_error = preview.exception()  # waits: the directory is complete before it is published
            if preview_error is not None:
                raise preview_error
            for name in list(self._maps):
                self._wait(name)
            publish_dir(tmp, self.out)
        except BaseException:
            self.abort()
            raise
        return self.out

    def _wait(self, name: str) -> None:
        started = self._maps.get(name)
        if started is not None:
            started[1].result()  # re-raises the background write's error

    def _write_json(self, p: Products) -> None:
        write_json(self.tmp / "sh.json", {
            "order": sh.ORDER,
            "radiance": p.sh_radiance.tolist(),
            "irradiance_over_pi": p.sh_irradiance_over_pi.tolist(),
            "webxr": sh.webxr(p.sh_radiance),
            "webxr_convention": "radiance coefficients, RGB interleaved; multiply band l by A_l (pi, 2pi/3, pi/4) for irradiance",
            "window": p.meta.get("sh_window", {"kind": "none"}),
        })
        write_json(self.tmp / "lights.json", {
            "method": p.meta.get("lights_method", "threshold"),
            "lights": [L.to_json() for L in p.lights],
            "threshold_luminance": float(p.extraction.threshold),
            "notes": p.extraction.notes,
        })

    def abort(self) -> None:
        """Drop the unpublished directory (after the background work on it has stopped)."""
        for _, fut in self._maps.values():
            fut.exception()
        for job in (self._row, self._env[1] if self._env is not None else None):
            if job is not None:
                job.exception()
        shutil.rmtree(self.tmp, ignore_errors=True)


def write_products(p: Products, out: str | os.PathLike, overwrite: bool = False) -> Path:
    """Write every product into ``out`` atomically (a temporary sibling directory, then rename).

    An existing ``out`` is refused unless ``overwrite``; even then it is replaced only after the
    new directory is complete.
    """
    return ProductsWriter(out, overwrite).finish(p)
