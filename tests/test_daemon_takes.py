"""Cheap takes for the daemon tests: one small simulated take, copied with variations and breakages.

Each breaker damages a copy in one of the ways the daemon must survive; the tests here check that
every breaker really produces a take the daemon's loader or bracket check refuses (so the soak
test's "bad" takes are bad for the stated reason, not by accident).
"""
from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from processing.errors import LightrigError
from processing.formats.take import read_take
from processing.pipeline import capture_from_take, check_capture, unwrap_capture

_CACHE: dict[str, Path] = {}


def base_take(root: Path, probe_size: int = 64, frame_format: str = "png") -> Path:
    """One recorded sim take (cached per session under ``root``)."""
    key = f"{root}:{probe_size}:{frame_format}"
    if key not in _CACHE:
        from rig.capture.record import record_sim_take

        _CACHE[key] = record_sim_take(root / f"base-{probe_size}-{frame_format}", seed=3, probe_size=probe_size,
                                      scene_size=(48, 32), frame_format=frame_format)
    return _CACHE[key]


def _manifest(d: Path) -> dict:
    return json.loads((d / "manifest.json").read_text())


def _write_manifest(d: Path, m) -> None:
    (d / "manifest.json").write_text(json.dumps(m))


def copy_take(src: Path, dst: Path, exposure_scale: float = 1.0) -> Path:
    """A copy of ``src``; ``exposure_scale`` != 1 rescales the recorded exposures (the radiance changes by 1/scale)."""
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("truth"))
    if exposure_scale != 1.0:
        m = _manifest(dst)
        for f in m["frames"]:
            f["exposure_us"] = max(1, int(round(f["exposure_us"] * exposure_scale)))
        _write_manifest(dst, m)
    return dst


def _probe_files(d: Path) -> list[str]:
    return [f["file"] for f in _manifest(d)["frames"] if f["role"] == "probe"]


def _edit_frames(d: Path, fn) -> None:
    m = _manifest(d)
    fn(m["frames"])
    _write_manifest(d, m)


def _float_frames(d: Path, bad: float) -> None:
    from processing.formats.image_files import decode_image, write_exr

    m = _manifest(d)
    for f in m["frames"]:
        if f["role"] != "probe":
            continue
        img = decode_image(d / f["file"]).astype(np.float32) / 255.0
        img[3, 5, 1] = bad
        os.unlink(d / f["file"])
        f["file"] = f["file"].replace(".png", ".exr")
        write_exr(d / f["file"], img)
    _write_manifest(d, m)


def _fill(d: Path, value: int) -> None:
    import cv2

    for name in _probe_files(d):
        img = cv2.imread(str(d / name), cv2.IMREAD_UNCHANGED)
        cv2.imwrite(str(d / name), np.full_like(img, value))


def _resize_one(d: Path) -> None:
    import cv2

    name = _probe_files(d)[1]
    img = cv2.imread(str(d / name), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(d / name), img[: img.shape[0] // 2])


def _symlink_out(d: Path) -> None:
    name = _probe_files(d)[0]
    outside = d.parent / f"{d.name}-outside.png"
    shutil.copy(d / name, outside)
    os.unlink(d / name)
    os.symlink(outside.resolve(), d / name)


def _set(key, value):
    def fn(d: Path) -> None:
        m = _manifest(d)
        m[key] = value
        _write_manifest(d, m)
    return fn


def _frame0(key, value):
    return lambda d: _edit_frames(d, lambda fr: fr[0].__setitem__(key, value))


def _probe_key(key, value):
    def fn(d: Path) -> None:
        m = _manifest(d)
        m["probe"][key] = value
        _write_manifest(d, m)
    return fn


# name -> (damage, words expected in the reason)
def _camera_key(key, value):
    def fn(d: Path) -> None:
        m = _manifest(d)
        m.setdefault("cameras", {}).setdefault("probe", {})[key] = value
        _write_manifest(d, m)
    return fn


def _as_16_bit(path: Path) -> None:
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert cv2.imwrite(str(path), img.astype(np.uint16) * 257)  # the same picture, 16-bit among 8-bit frames


BREAKERS = {
    "truncated_png": (lambda d: (d / _probe_files(d)[2]).write_bytes((d / _probe_files(d)[2]).read_bytes()[:600]), "unreadable"),
    "garbage_png": (lambda d: (d / _probe_files(d)[1]).write_bytes(os.urandom(700)), "unreadable"),
    "empty_png": (lambda d: (d / _probe_files(d)[0]).write_bytes(b""), "unreadable"),
    "manifest_truncated": (lambda d: (d / "manifest.json").write_text((d / "manifest.json").read_text()[:300]), "json"),
    "manifest_binary": (lambda d: (d / "manifest.json").write_bytes(b"\xff\xfe\x00\x81garbage"), "json"),
    "manifest_list": (lambda d: (d / "manifest.json").write_text("[1, 2]"), "object"),
    "unknown_version": (_set("version", 2), "version"),
    "wrong_format": (_set("format", "not-a-take"), "format"),
    "no_manifest": (lambda d: os.unlink(d / "manifest.json"), "manifest"),
    "no_frames": (_set("frames", []), "frames"),
    "path_parent": (_frame0("file", "../escape.png"), "leaves"),
    "path_absolute": (_frame0("file", "/etc/hostname"), "leaves"),
    "path_symlink": (_symlink_out, "leaves"),
    "missing_frame": (lambda d: os.unlink(d / _probe_files(d)[3]), "missing"),
    "nan_exr": (lambda d: _float_frames(d, np.nan), "nan"),
    "inf_exr": (lambda d: _float_frames(d, np.inf), "inf"),
    "all_black": (lambda d: _fill(d, 0), "black"),
    "all_white": (lambda d: _fill(d, 255), "white"),
    "negative_exposure": (_frame0("exposure_us", -5), "exposure"),
    "zero_gain": (_frame0("gain", 0), "gain"),
    "duplicate_frame": (lambda d: _edit_frames(d, lambda fr: fr.append(dict(fr[0]))), "twice"),
    "size_mismatch": (_resize_one, "size"),
    "mixed_bit_depth": (lambda d: _as_16_bit(d / _probe_files(d)[1]), "bit depth"),
    "distortion_count": (_camera_key("intrinsics", {"fx": 60.0, "fy": 60.0, "cx": 32.0, "cy": 32.0, "distortion": [0.1]}),
                         "coefficients"),
    "response_garbage": (_camera_key("response", {"model": "table", "table": [1, 2]}), "response"),
    "radiance_per_unit_zero": (_camera_key("radiance_per_unit", 0), "radiance_per_unit"),
    "radiance_per_unit_text": (_camera_key("radiance_per_unit", "bright"), "radiance_per_unit"),
    "camera_not_object": (lambda d: _set("cameras", {"probe": 7})(d), "must be an object"),
    "same_exposures": (lambda d: _edit_frames(d, lambda fr: [f.__setitem__("exposure_us", 1000) for f in fr]), "contradicts"),
    "ball_outside": (_probe_key("center_px", [500.0, 500.0]), "leaves"),
    "unknown_probe": (_probe_key("type", "cube"), "probe type"),
    "bad_rotation": (_set("probe_to_world", [[2, 0, 0], [0, 1, 0], [0, 0, 1]]), "rotation"),
}


def broken_take(src: Path, dst: Path, kind: str) -> Path:
    copy_take(src, dst)
    BREAKERS[kind][0](dst)
    return dst


def refused(path: Path) -> LightrigError | None:
    """The daemon's loader + bracket check + merge/unwrap on a take: the error, or None if accepted."""
    try:
        with read_take(path, map_frames=True) as take:
            capture = capture_from_take(take)
            check_capture(capture)
            unwrap_capture(capture, 32)
    except LightrigError as exc:
        return exc
    return None


def refusal(path: Path) -> str:
    """The error text of ``refused``, or '' if accepted."""
    exc = refused(path)
    return "" if exc is None else str(exc)


# The error kind each breaker must be refused with (processing.errors.KINDS), named where the
# error is raised, whatever the take's name or path says.
EXPECTED_KINDS = {
    "truncated_png": "unreadable_image", "garbage_png": "unreadable_image", "empty_png": "unreadable_image",
    "manifest_truncated": "manifest", "manifest_binary": "manifest", "manifest_list": "manifest",
    "unknown_version": "version", "wrong_format": "version", "no_manifest": "manifest", "no_frames": "missing_frame",
    "path_parent": "path_escape", "path_absolute": "path_escape", "path_symlink": "path_escape",
    "missing_frame": "missing_frame", "nan_exr": "non_finite", "inf_exr": "non_finite", "all_black": "all_black",
    "all_white": "all_white", "negative_exposure": "manifest", "zero_gain": "manifest", "duplicate_frame": "manifest",
    "size_mismatch": "unreadable_image", "mixed_bit_depth": "unreadable_image", "distortion_count": "manifest",
    "response_garbage": "manifest", "radiance_per_unit_zero": "manifest", "radiance_per_unit_text": "manifest",
    "camera_not_object": "manifest", "same_exposures": "exposures", "ball_outside": "manifest",
    "unknown_probe": "manifest", "bad_rotation": "manifest",
}


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> Path:
    return base_take(tmp_path_factory.mktemp("takes"))


def test_base_take_is_accepted(base, tmp_path):
    assert refusal(copy_take(base, tmp_path / "good")) == ""
    assert refusal(copy_take(base, tmp_path / "scaled", exposure_scale=2.0)) == ""


@pytest.mark.parametrize("kind", sorted(BREAKERS))
def test_every_breaker_is_refused_for_its_reason(base, tmp_path, kind):
    msg = refusal(broken_take(base, tmp_path / f"bad-{kind}", kind))
    assert msg, f"{kind} was accepted"
    assert BREAKERS[kind][1] in msg.lower(), msg
    assert "\n" not in msg


@pytest.mark.parametrize("kind", sorted(BREAKERS))
def test_every_breaker_has_its_kind_whatever_the_take_is_called(base, tmp_path, kind):
    from processing.errors import KINDS

    # names that once fooled a classifier reading messages: "version", "inf", "nan", "manifest"
    exc = refused(broken_take(base, tmp_path / "conversion-01-infinity-nan-manifest" / kind, kind))
    assert exc is not None and exc.kind == EXPECTED_KINDS[kind] and exc.kind in KINDS, (kind, exc)


def test_every_kind_is_documented():
    import re

    from processing.errors import KINDS

    doc = (Path(__file__).resolve().parents[1] / "docs" / "daemon.md").read_text(encoding="utf-8")
    assert set(KINDS) <= set(re.findall(r"^\| `([a-z_]+)` \|", doc, flags=re.M)), "docs/daemon.md's kinds table"


def test_tiff_takes_are_mapped_and_broken_tiffs_refused(tmp_path_factory, tmp_path):
    base_tif = base_take(tmp_path_factory.mktemp("tiff"), frame_format="tiff")
    good = copy_take(base_tif, tmp_path / "good")
    take = read_take(good, map_frames=True)
    assert len(take.mapped) == len(take.role("probe")) + len(take.role("scene"))  # every frame mapped, none read
    png = read_take(base_take(tmp_path_factory.mktemp("png")), map_frames=True)
    for a, b in zip(take.role("probe"), png.role("probe")):
        np.testing.assert_array_equal(take.image(a), png.image(b))  # the same pixels as the PNG take's
    first = take.role("probe")[0]
    pixels = take.image(first).copy()
    take.release()
    assert take.mapped == [] and first.file not in take.images  # no unprotected mapping is kept
    np.testing.assert_array_equal(take.image(first), pixels)  # read again from the file
    assert read_take(good, map_frames=False).mapped == []  # [daemon] map_frames = false: read, not mapped
    assert refusal(good) == ""
    cut = copy_take(base_tif, tmp_path / "cut")
    f = cut / _probe_files(cut)[2]
    f.write_bytes(f.read_bytes()[:-500])
    assert "unreadable" in refusal(cut).lower()
    junk = copy_take(base_tif, tmp_path / "junk")
    (junk / _probe_files(junk)[1]).write_bytes(b"II*\x00" + os.urandom(600))
    assert "unreadable" in refusal(junk).lower()


def test_a_take_mixing_mapped_and_decoded_frames_merges_as_an_all_decoded_one(tmp_path_factory, tmp_path):
    # An LZW frame among plain ones: some frames mapped (read-only arrays), one decoded (writable).
    import cv2


    base_tif = base_take(tmp_path_factory.mktemp("tiff-mix"), frame_format="tiff")
    mixed = copy_take(base_tif, tmp_path / "mixed")
    f = mixed / _probe_files(mixed)[2]
    assert cv2.imwrite(str(f), cv2.imread(str(f), cv2.IMREAD_UNCHANGED), [cv2.IMWRITE_TIFF_COMPRESSION, 5])
    take = read_take(mixed, map_frames=True)
    assert 0 < len(take.mapped) < len(take.frames)
    env = unwrap_capture(capture_from_take(take), 32).env
    ref = unwrap_capture(capture_from_take(read_take(mixed, map_frames=False)), 32).env
    np.testing.assert_array_equal(env.radiance, ref.radiance)
    take.release()


def test_a_manifest_with_a_byte_order_mark_is_read(base, tmp_path):
    d = copy_take(base, tmp_path / "bom")
    (d / "manifest.json").write_bytes(b"\xef\xbb\xbf" + (d / "manifest.json").read_bytes())
    assert refusal(d) == ""
