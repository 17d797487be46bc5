"""The take format: a directory with ``manifest.json`` and frame files (see docs/take-format.md).

This module is the one piece that ``rig``, ``drivers.sim`` playback and ``processing`` all share, so
it depends only on the standard library and numpy (OpenCV is imported lazily to read and write
images). Reading validates everything once; writing goes to a temporary directory that is renamed
into place, and never replaces an existing take.
"""
from __future__ import annotations

import json
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from processing.errors import InputError, TakeError
from processing.formats import limits
from processing.formats.atomic import atomic_dir
from processing.formats.image_files import decode_bytes, read_exr, write_encoded
from processing.formats.members import open_member, read_fd
from processing.formats.raw_frames import RawDecoded, check_raw_frame, decode_raw_frame, is_raw_name
from processing.probe.geometry import ProbeGeometry, probe_from_json
from processing.probe.intrinsics import Intrinsics, is_number

FORMAT = "lightrig-take"
VERSION = 1
ROLES = ("probe", "scene")
MAX_EXPOSURE_US = 3_600_000_000


@dataclass(frozen=True)
class FrameMetadata:
    """What a camera reports for one frame: the values actually used, never the ones requested.

    exposure_us: exposure time in integer microseconds. gain: analogue gain as a multiplier (1 = base
    sensitivity). sequence: the camera's frame counter. timestamp_ns: exposure start on the host's
    monotonic clock, in nanoseconds.
    """

    exposure_us: int
    gain: float
    sequence: int
    timestamp_ns: int
    extra: dict = field(default_factory=dict)


@dataclass(frozen=True)
class EncodedFile:
    """A frame's file as the camera wrote it (a RAW file), kept to be stored in the take unchanged.

    A driver puts one under ``FrameMetadata.extra[ENCODED_KEY]``; ``frame_records`` takes it out
    (it is not manifest JSON) and names the frame's file with its suffix.
    """

    suffix: str
    data: bytes = field(repr=False)


ENCODED_KEY = "encoded_file"


@dataclass(frozen=True)
class Frame:
    """One captured image (H, W, 3) RGB (uint8, uint16 or float32) with its metadata."""

    image: np.ndarray
    meta: FrameMetadata


@dataclass(frozen=True)
class FrameRecord:
    """A frame as listed in a manifest."""

    role: str
    file: str
    exposure_us: int
    gain: float
    sequence: int
    timestamp_ns: int
    extra: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        d = {
            "role": self.role,
            "file": self.file,
            "exposure_us": int(self.exposure_us),
            "gain": float(self.gain),
            "sequence": int(self.sequence),
            "timestamp_ns": int(self.timestamp_ns),
        }
        d.update(self.extra)
        return d


@dataclass
class Take:
    """A take read and validated once: manifest, frame records and (when loaded) their images.

    A context manager: leaving the ``with`` block releases frames mapped with ``map_frames``
    (``release``), so their files may be rewritten again. ``raw``: per RAW frame file, what it was
    read as (``processing.formats.raw_frames.RawDecoded``: its mosaic and stated exposure); a
    Bayer RAW frame enters ``images`` when ``image`` first asks for it (its development).
    """

    root: Path
    manifest: dict
    frames: list[FrameRecord]
    images: dict[str, np.ndarray] = field(default_factory=dict)
    mapped: list = field(default_factory=list, repr=False)  # processing.formats.tiff.MappedFrame of mapped frames
    raw: dict[str, RawDecoded] = field(default_factory=dict, repr=False)
    _probe: ProbeGeometry | None = field(default=None, repr=False, compare=False)

    @property
    def name(self) -> str:
        return self.root.name

    def release(self) -> None:
        """Give up the leases of frames read with ``map_frames``: call once done with their pixels.

        The mapped arrays are dropped from ``images`` (a later ``image`` reads the file again), since
        once released nothing keeps a program from truncating the file under the mapping.
        """
        for frame in self.mapped:
            frame.release()
        mapped = {id(f.pixels) for f in self.mapped}
        for name in [n for n, img in self.images.items() if id(img) in mapped]:
            del self.images[name]
        self.mapped.clear()

    def __enter__(self) -> Take:
        return self

    def __exit__(self, *exc) -> None:
        self.release()

    def role(self, role: str) -> list[FrameRecord]:
        return [f for f in self.frames if f.role == role]

    def image(self, rec: FrameRecord) -> np.ndarray:
        if rec.file not in self.images:
            raw = self.raw_frame(rec)
            self.images[rec.file] = raw.image if raw is not None else self._read(rec)
        return self.images[rec.file]

    def raw_frame(self, rec: FrameRecord) -> RawDecoded | None:
        """A RAW frame's mosaic and stated exposure (``RawDecoded``); None for a frame that is not RAW."""
        if not is_raw_name(rec.file):
            return None
        if rec.file not in self.raw:
            self._read(rec)
        return self.raw[rec.file]

    def frame_size(self, rec: FrameRecord) -> tuple[int, int]:
        """A frame's (height, width) in pixels, without developing a RAW frame."""
        raw = self.raw_frame(rec)
        if raw is not None and raw.mosaic is not None:
            return raw.mosaic.raw.shape[0], raw.mosaic.raw.shape[1]
        return self.image(rec).shape[:2]

    def _read(self, rec: FrameRecord) -> np.ndarray | None:
        """A frame read from its file; a RAW frame goes to ``raw`` (None returned, nothing developed)."""
        fd = open_member(self.root, rec.file, f"take {self.root}: frame file")
        try:
            img, raw = _decode_frame(fd, self.root, rec.file)
        finally:
            os.close(fd)
        if raw is not None:
            self.raw[rec.file] = raw
        return img

    @property
    def probe(self) -> ProbeGeometry:
        """The probe's geometry (``processing.probe.geometry``), read from the manifest once."""
        if self._probe is None:
            self._probe = probe_from_json(self.manifest["probe"])
        return self._probe

    def intrinsics(self, role: str) -> Intrinsics | None:
        """A camera's intrinsics from the manifest (None when it records none); ``width`` and
        ``height`` default to its first frame's size."""
        rec = self.camera(role).get("intrinsics")
        if not rec:
            return None
        frames = self.role(role)
        h, w = self.frame_size(frames[0]) if frames else (0, 0)
        return Intrinsics.from_json(rec, w, h)

    @property
    def probe_to_world(self) -> np.ndarray:
        return np.asarray(self.manifest["probe_to_world"], dtype=np.float64)

    def camera(self, role: str) -> dict:
        return self.manifest.get("cameras", {}).get(role, {})


def _take_kind(exc: InputError) -> str:
    return exc.kind if exc.kind != "input" else "manifest"


def _fail(root: Path, msg: str, kind: str = "manifest") -> TakeError:
    return TakeError(f"take {root}: {msg}", kind=kind)


def _is_int(x: Any) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _safe_member(root: Path, name: Any) -> Path:
    if not isinstance(name, str) or not name:
        raise _fail(root, f"frame file name {name!r} is not a non-empty string")
    try:
        os.fsencode(name)
    except UnicodeEncodeError:  # a lone surrogate no file name's bytes decode to
        raise _fail(root, f"frame file name {name!r} is not a file name this system can hold") from None
    if "\x00" in name or len(name) > 4096:
        raise _fail(root, f"frame file name {name[:80]!r} is not a file name this system can hold")
    p = Path(name)
    if p.is_absolute() or ".." in p.parts or "\\" in name:
        raise _fail(root, f"frame file {name!r} leaves the take directory", "path_escape")
    try:
        full = (root / p).resolve()
    except (OSError, RuntimeError):  # a symlink loop (RuntimeError before Python 3.13)
        raise _fail(root, f"frame file {name!r} is a symlink loop", "path_escape") from None
    if root.resolve() not in full.parents:
        raise _fail(root, f"frame file {name!r} leaves the take directory", "path_escape")
    return full


def _rotation(root: Path, m: Any, key: str) -> None:
    try:
        r = np.asarray(m, dtype=np.float64)
    except (TypeError, ValueError):
        raise _fail(root, f"'{key}' is not a 3x3 matrix") from None
    if r.shape != (3, 3) or not np.isfinite(r).all():
        raise _fail(root, f"'{key}' is not a finite 3x3 matrix")
    if np.abs(r @ r.T - np.eye(3)).max() > 1e-4 or np.linalg.det(r) < 0:
        raise _fail(root, f"'{key}' is not a rotation (orthonormal, det +1)")


def parse_manifest(root: Path, m: Any) -> list[FrameRecord]:
    """Validate a manifest dict; return its frame records. Raises TakeError with one line."""
    if not isinstance(m, dict):
        raise _fail(root, "manifest is not a JSON object")
    if m.get("format") != FORMAT:
        raise _fail(root, f"manifest format is {m.get('format')!r}, expected {FORMAT!r}", "version")
    v = m.get("version")
    if v != VERSION:
        raise _fail(root, f"unsupported take version {v!r} (this lightrig reads version {VERSION})", "version")
    try:
        probe_from_json(m.get("probe"))
    except InputError as exc:
        raise _fail(root, str(exc), _take_kind(exc)) from None
    # Required: assuming the identity would silently turn the world upside down (OpenCV's camera
    # y axis points down, the world's up).
    if "probe_to_world" not in m:
        raise _fail(root, "manifest has no 'probe_to_world' rotation (camera frame to world; see docs/take-format.md)")
    _rotation(root, m["probe_to_world"], "probe_to_world")
    cams = m.get("cameras", {})
    if not isinstance(cams, dict):
        raise _fail(root, "'cameras' must be an object")
    for role, cam in cams.items():
        if not isinstance(cam, dict):
            raise _fail(root, f"cameras.{role} must be an object")
        rpu = cam.get("radiance_per_unit")
        if is_number(rpu) and rpu > 0 and not 1e-30 <= rpu <= 1e30:
            raise _fail(root, f"cameras.{role}.radiance_per_unit = {rpu:g} is out of range (1e-30..1e30)", "implausible")
        if rpu is not None and not (is_number(rpu) and rpu > 0):
            raise _fail(root, f"cameras.{role}.radiance_per_unit must be a positive number (radiance of a normalised "
                              f"value of 1 at 1 s, gain 1), got {rpu!r}")
        if cam.get("intrinsics") is not None:
            try:
                Intrinsics.from_json(cam["intrinsics"])
            except InputError as exc:
                raise _fail(root, f"cameras.{role}.{exc}", _take_kind(exc)) from None
    frames = m.get("frames")
    if not isinstance(frames, list) or not frames:
        raise _fail(root, "manifest has no 'frames' list", "missing_frame")
    if len(frames) > limits.MAX_FRAMES:
        raise _fail(root, f"manifest lists {len(frames)} frames, over the {limits.MAX_FRAMES} a take may have", "too_large")
    out: list[FrameRecord] = []
    seen: set[str] = set()
    for i, f in enumerate(frames):
        if not isinstance(f, dict):
            raise _fail(root, f"frame {i} is not an object")
        role = f.get("role")
        if role not in ROLES:
            raise _fail(root, f"frame {i}: role {role!r} is not one of {', '.join(ROLES)}")
        _safe_member(root, f.get("file"))
        if f["file"] in seen:
            raise _fail(root, f"frame {i}: file {f['file']!r} is listed twice")
        seen.add(f["file"])
        if not (_is_int(f.get("exposure_us")) and 0 < f["exposure_us"] <= MAX_EXPOSURE_US):
            raise _fail(root, f"frame {i}: 'exposure_us' must be a positive integer of microseconds, "
                              f"at most {MAX_EXPOSURE_US} (1 hour)")
        if not (is_number(f.get("gain")) and f["gain"] > 0):
            raise _fail(root, f"frame {i}: 'gain' must be a positive number (multiplier)")
        if not 1e-6 <= f["gain"] <= 1e6:
            raise _fail(root, f"frame {i}: 'gain' = {f['gain']:g} is no camera's gain (1e-6..1e6)", "implausible")
        for k in ("sequence", "timestamp_ns"):
            if not _is_int(f.get(k)):
                raise _fail(root, f"frame {i}: '{k}' must be an integer")
        known = {"role", "file", "exposure_us", "gain", "sequence", "timestamp_ns"}
        out.append(
            FrameRecord(role, f["file"], f["exposure_us"], float(f["gain"]), f["sequence"], f["timestamp_ns"],
                        {k: f[k] for k in f if k not in known})
        )
    if not any(r.role == "probe" for r in out):
        raise _fail(root, "take has no probe frames", "missing_frame")
    return out


def read_image(root: Path, rel: str) -> np.ndarray:
    """Read frame ``rel`` of the take at ``root`` as RGB (uint8, uint16 or float32), opened as
    ``processing.formats.members`` opens take files. Raises TakeError if missing or unreadable."""
    fd = open_member(root, rel, f"take {root}: frame file")
    try:
        img, raw = _decode_frame(fd, root, rel)
        return raw.image if raw is not None else img
    finally:
        os.close(fd)


def _decode_frame(fd: int, root: Path, rel: str) -> tuple[np.ndarray | None, RawDecoded | None]:
    """A frame's pixels, or for a RAW frame what it was read as (its mosaic, its stated exposure;
    developed only when asked for)."""
    if is_raw_name(rel):  # DNG, CR2, CR3, NEF, ARW
        return None, decode_raw_frame(fd, f"frame file {root / rel}")
    return _decode_image(fd, root, rel), None


def _decode_image(fd: int, root: Path, rel: str) -> np.ndarray:
    if os.pread(fd, 4, 0) == limits.EXR_MAGIC:
        # Float frames (linear cameras, tests); NaN/Inf are kept here for the checks to name.
        try:
            return read_exr(f"/proc/self/fd/{fd}")
        except InputError as exc:
            msg = str(exc).split(": ", 1)[-1]
            raise TakeError(f"frame file {root / rel} is unreadable ({msg})", kind="unreadable_image") from None
    img = decode_bytes(read_fd(fd, limits.MAX_FRAME_BYTES, f"take {root}: frame {rel}"))
    if img is None:
        raise TakeError(f"frame file {root / rel} is unreadable or not an image", kind="unreadable_image")
    return img


def read_take(path: str | os.PathLike, load_images: bool = True, map_frames: bool = False,
              max_memory_mb: int = 0, follow_root: bool = True) -> Take:
    """Read and validate a take directory. With ``load_images`` every frame is decoded now.

    Every file is opened once, as it is (``processing.formats.members``: no symlink followed, no
    FIFO waited on), and the checks are made on what was opened. Before anything is decoded, the
    manifest's size, the frame count, each frame file's size and declared pixels, and the memory
    the take will need are checked against ``processing.formats.limits`` (``max_memory_mb``: the
    budget; 0, half the machine's memory): a take over any of them is refused as ``too_large``.

    ``map_frames``: uncompressed TIFF frames are mapped from their files instead of copied (no read
    at all: the merge reads the page cache), each under a read lease that keeps other programs from
    rewriting the file until ``Take.release`` (``processing.formats.tiff.map_uncompressed``); frames
    that cannot be mapped are read as usual. For a caller that releases the take when done (the
    daemon). ``follow_root``: False refuses a take whose directory is itself a symlink.
    """
    root = Path(path)
    if not root.is_dir() or (not follow_root and root.is_symlink()):
        raise TakeError(f"take {root}: not a directory", kind="not_a_take")
    m = _read_manifest(root)
    frames = parse_manifest(root, m)
    take = Take(root, m, frames)
    fds: dict[str, int] = {}
    try:
        for rec in frames:
            fds[rec.file] = open_member(root, rec.file, f"take {root}: frame file")
        if load_images:
            _check_limits(root, frames, fds, max_memory_mb)
            _load(take, fds, map_frames)
    except BaseException:
        take.release()
        raise
    finally:
        for fd in fds.values():
            os.close(fd)
    return take


def _load(take: Take, fds: dict[str, int], map_frames: bool) -> None:
    """Every frame's pixels into ``take.images``, mapped where asked and possible, else decoded."""
    from processing.threads import pool

    todo = take.frames
    if map_frames:
        from processing.formats.tiff import map_uncompressed

        todo = []
        for rec in take.frames:
            is_tiff = os.pread(fds[rec.file], 4, 0) in limits.TIFF_MAGICS and not is_raw_name(rec.file)
            hit = map_uncompressed(None, fd=fds[rec.file]) if is_tiff else None
            if hit is None:
                todo.append(rec)
            else:
                take.mapped.append(hit)
                take.images[rec.file] = hit.pixels
    # Decoding dominates reading a take; OpenCV releases the GIL, so decode frames in parallel.
    decode = pool("decode", max(2, min(8, os.cpu_count() or 2)))
    for rec, (img, raw) in zip(todo, decode.map(lambda r: _decode_frame(fds[r.file], take.root, r.file), todo)):
        if raw is not None:
            take.raw[rec.file] = raw
            if raw.mosaic is None:  # developed as it was read (not Bayer)
                take.images[rec.file] = raw.image
        else:
            take.images[rec.file] = img
    # the manifest's order (a Bayer RAW frame enters when developed)
    take.images = {rec.file: take.images[rec.file] for rec in take.frames if rec.file in take.images}


def _read_manifest(root: Path) -> Any:
    """The manifest's JSON, read only if it is a regular file of the take of a sane size."""
    if (root / "manifest.json").is_symlink():
        raise _fail(root, "manifest.json is a symlink; lightrig reads only the take's own files", "path_escape")
    try:
        fd = open_member(root, "manifest.json", f"take {root}", kind="manifest")
    except TakeError as exc:
        if exc.kind == "missing_frame":
            raise _fail(root, "no manifest.json") from None
        raise
    try:
        text = read_fd(fd, limits.MAX_MANIFEST_BYTES, f"take {root}: manifest.json")
    finally:
        os.close(fd)
    try:
        return json.loads(text.decode("utf-8-sig"))  # a byte-order mark (some editors write one) is fine
    except (UnicodeDecodeError, ValueError) as exc:  # ValueError: bad JSON, or an integer of 4300+ digits
        raise _fail(root, f"manifest.json is not valid JSON ({str(exc)[:200]})") from None
    except RecursionError:
        raise _fail(root, "manifest.json is not valid JSON (nested too deeply)") from None


def _check_limits(root: Path, frames: list[FrameRecord], fds: dict[str, int], max_memory_mb: int) -> None:
    """Every frame file's size and declared pixels, and the take's memory, before any decoding."""
    decoded, probe_pixels = [], 0
    for rec in frames:
        check = check_raw_frame if is_raw_name(rec.file) else limits.check_frame
        n, pixels = check(fds[rec.file], f"take {root}: frame {rec.file}")
        decoded.append(n)
        if rec.role == "probe":
            probe_pixels = max(probe_pixels, pixels)
    limits.check_take_memory(decoded, probe_pixels, limits.memory_budget(max_memory_mb), f"take {root}")


FRAME_FORMATS = ("png", "tiff")


def _write_image(path: Path, img: np.ndarray | bytes) -> None:
    import cv2

    if isinstance(img, bytes):  # a file already encoded (a RAW frame's DNG): written as it is
        with open(path, "wb") as fh:
            fh.write(img)
        return
    # TIFF frames are stored uncompressed: ten times faster to read than PNG, for latency-bound rigs.
    params = [cv2.IMWRITE_TIFF_COMPRESSION, 1] if path.suffix.lower() in (".tif", ".tiff") else []
    try:
        write_encoded(path, np.ascontiguousarray(img), path.suffix.lower(), params)
    except InputError:
        raise TakeError(f"could not write frame {path}") from None


def write_take(path: str | os.PathLike, manifest: dict, frames: Sequence[tuple[FrameRecord, np.ndarray]],
               extras=None) -> Path:
    """Write a take atomically: into a temporary sibling directory, then renamed to ``path``.

    ``manifest`` holds everything but ``format``, ``version`` and ``frames``. ``extras``, if given,
    is called with the temporary directory to add files (ground truth, logs) before the rename.
    Refuses to replace an existing path: nothing a user captured is ever overwritten.
    """
    root = Path(path)
    if root.exists():
        raise TakeError(f"take {root} already exists; choose another --out (existing takes are never overwritten)")
    root.parent.mkdir(parents=True, exist_ok=True)
    full = {"format": FORMAT, "version": VERSION, **manifest, "frames": [r.to_json() for r, _ in frames]}
    parse_manifest(root, full)  # never write what we could not read back
    with atomic_dir(root) as tmp:
        for rec, img in frames:
            _write_image(tmp / rec.file, img)
        with open(tmp / "manifest.json", "w", encoding="utf-8") as fh:
            json.dump(full, fh, indent=1)
            fh.flush()
            os.fsync(fh.fileno())
        if extras is not None:
            extras(tmp)
    return root


def frame_records(role: str, frames: Iterable[Frame], prefix: str | None = None,
                  frame_format: str = "png") -> list[tuple[FrameRecord, np.ndarray]]:
    """Name a camera's frames ``{prefix}_{i:03d}.png`` (or ``.tif``) and turn their metadata into records.

    ``frame_format``: ``png`` (lossless, compact) or ``tiff`` (uncompressed: about 3x the disk, but
    decoding a take is ten times faster, which matters to a latency-bound daemon).
    """
    if frame_format not in FRAME_FORMATS:
        raise TakeError(f"unknown frame format {frame_format!r} (known: {', '.join(FRAME_FORMATS)})")
    ext = ".tif" if frame_format == "tiff" else ".png"
    out = []
    prefix = prefix or role
    for i, fr in enumerate(frames):
        m = fr.meta
        extra = dict(m.extra)
        enc = extra.pop(ENCODED_KEY, None)
        name, image = f"{prefix}_{i:03d}{ext}", fr.image
        if isinstance(enc, EncodedFile):  # the camera's own file (RAW), stored as it is
            if not is_raw_name(f"frame{enc.suffix}"):
                raise TakeError(f"frame {i}: a camera file {enc.suffix!r} is not a RAW file a take holds")
            name, image = f"{prefix}_{i:03d}{enc.suffix.lower()}", enc.data
        out.append((FrameRecord(role, name, int(m.exposure_us), float(m.gain), int(m.sequence),
                                int(m.timestamp_ns), extra), image))
    return out
