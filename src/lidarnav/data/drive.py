"""The drive layout on disk, read and written: KITTI raw plus a map, a route and maneuver labels.

A drive is a folder::

    velodyne_points/data/%010d.bin    float32 [N, 4] x y z reflectance, one file per frame
    velodyne_points/timestamps.txt    one time per frame, `2011-09-26 13:02:25.964389445`
    oxts/data/%010d.txt               one line of the 30 OXTS fields (OXTS_FIELDS) per frame
    oxts/timestamps.txt               one time per OXTS packet, same format
    map.osm                           optional: the OpenStreetMap extract the drive is in
    route.json                        optional: {"latlon": [[lat, lon], ...]}, the planned route
                                      as WGS84 waypoints in driving order (independent of OSM
                                      node ids, so a real drive's route can come from any planner)
    maneuvers.txt                     optional: one label per frame, one of MANEUVERS

Real cars and the simulator write the same layout; `DriveWriter` writes it and `Drive` reads it,
including real KITTI raw drives where parts (scans, OXTS) are missing. A bad frame (missing,
unreadable or truncated scan, no points, non-finite values or corrupt returns beyond
CORRUPT_RANGE_M, missing or unreadable OXTS file, a line short of fields or with text for a
number) is recorded in `Drive.bad_frames` and skipped by `Drive.frames`; it never stops a long
run. A malformed file of the whole drive (timestamps, maneuvers, route) is a DriveError naming
the file and the line.
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lidarnav.files import write_atomic

log = logging.getLogger(__name__)

OXTS_FIELDS = (
    "lat", "lon", "alt", "roll", "pitch", "yaw", "vn", "ve", "vf", "vl", "vu",
    "ax", "ay", "az", "af", "al", "au", "wx", "wy", "wz", "wf", "wl", "wu",
    "posacc", "velacc", "navstat", "numsats", "posmode", "velmode", "orimode",
)  # fmt: skip
OXTS_DTYPE = np.dtype([(name, np.float64) for name in OXTS_FIELDS])
MANEUVERS = ("lane_stable", "turn", "junk")
POINT_BYTES = 16  # float32 x y z reflectance
STAMP_CHARS = len("2011-09-26 13:02:25.964389445")

# The HDL-64E ranges to 120 m (datasheet); its returns near that range scatter a few centimetres
# beyond it (range noise), so the cut lies well past it: no genuine return lies beyond, while a
# corrupt one (a point 1,000 km out) does. The runtime drops such returns (deploy.runtime.clean_scan).
CORRUPT_RANGE_M = 200.0

SCAN_DIR = Path("velodyne_points")
OXTS_DIR = Path("oxts")


class DriveError(ValueError):
    """A drive lacks a part that was asked for, or a file of it is malformed."""


class BadFrameError(DriveError):
    """One frame of a drive cannot be used; carries the frame index."""

    def __init__(self, index: int, reason: str) -> None:
        super().__init__(f"frame {index}: {reason}")
        self.index = index
        self.reason = reason


@dataclass(frozen=True)
class Frame:
    """One usable frame: its index, time (s), scan [N, 4] and OXTS record (a numpy void)."""

    index: int
    timestamp: float
    scan: np.ndarray
    oxts: np.void


# ---------------------------------------------------------------------------- timestamps


def parse_timestamps(text: str) -> np.ndarray:
    """KITTI timestamp lines -> float64 seconds since the epoch; DriveError naming the first
    malformed line (1-based).

    An unterminated last line counts only if it is a whole stamp, so a line that a killed writer
    left half written is ignored.
    """
    lines = text.split("\n")
    if len(lines[-1].strip()) != STAMP_CHARS:
        lines.pop()
    ns = []
    for number, line in enumerate(lines, 1):
        if line.strip():
            try:
                ns.append(np.datetime64(line.strip().replace(" ", "T"), "ns"))
            except ValueError as err:
                raise DriveError(f"malformed timestamp line {number}: {err}") from None
    return (np.array(ns).astype(np.int64) * 1e-9).astype(np.float64) if ns else np.zeros(0)


def format_timestamp(seconds: float) -> str:
    """Seconds since the epoch -> KITTI timestamp text (nanosecond digits)."""
    ns = np.datetime64(int(round(seconds * 1e9)), "ns")
    return str(ns).replace("T", " ")


def _unreadable(err: OSError | UnicodeDecodeError) -> str:
    """Why a file cannot be read as text, without its path (the caller names the file)."""
    return f"cannot be read as text ({getattr(err, 'strerror', None) or err})"


def _read_text(path: Path) -> str:
    """A text file of a drive; DriveError naming it if it cannot be read or is not text."""
    try:
        return path.read_text()
    except (OSError, UnicodeDecodeError) as err:
        raise DriveError(f"{path}: {_unreadable(err)}") from None


def _read_timestamps(path: Path) -> np.ndarray | None:
    if not path.exists():
        return None
    text = _read_text(path)
    try:
        return parse_timestamps(text)
    except DriveError as err:
        raise DriveError(f"{path}: {err}") from None


# ---------------------------------------------------------------------------- reading


def read_scan(path: Path, index: int = -1) -> np.ndarray:
    """Read one KITTI .bin scan as float32 [N, 4]; raise BadFrameError (naming the file and the
    frame) if it is unusable: missing, unreadable, truncated, empty, with non-finite points or
    with corrupt returns beyond CORRUPT_RANGE_M."""
    if not path.exists():
        raise BadFrameError(index, f"scan file {path.name} missing")
    try:
        data = path.read_bytes()
    except OSError as err:
        raise BadFrameError(index, f"scan {path.name} cannot be read ({err.strerror or err})") from None
    if len(data) % POINT_BYTES:
        raise BadFrameError(index, f"scan {path.name} truncated ({len(data)} bytes, not a multiple of {POINT_BYTES})")
    if not data:
        raise BadFrameError(index, f"scan {path.name} has no points")
    scan = np.frombuffer(data, dtype=np.float32).reshape(-1, 4).copy()
    if not np.isfinite(scan).all():
        bad = int((~np.isfinite(scan).all(axis=1)).sum())
        raise BadFrameError(index, f"scan {path.name} has {bad} non-finite points")
    with np.errstate(over="ignore"):  # a huge coordinate squares to inf: beyond the range
        far = int(((scan[:, :3].astype(np.float64) ** 2).sum(axis=1) > CORRUPT_RANGE_M ** 2).sum())
    if far:
        raise BadFrameError(index, f"scan {path.name} has {far} corrupt returns beyond {CORRUPT_RANGE_M:g} m")
    return scan


def parse_oxts_line(line: str, index: int = -1) -> np.void:
    """One OXTS text line -> a record with the 30 named fields; BadFrameError if short or not numbers."""
    parts = line.split()
    if len(parts) < len(OXTS_FIELDS):
        raise BadFrameError(index, f"OXTS line has {len(parts)} of {len(OXTS_FIELDS)} values")
    try:
        values = tuple(float(v) for v in parts[: len(OXTS_FIELDS)])
    except ValueError:
        raise BadFrameError(index, "OXTS line has a value that is not a number") from None
    return np.array(values, dtype=OXTS_DTYPE)[()]


class Drive:
    """A drive in the drive layout (see the module docstring), read lazily.

    `len(drive)` is the number of frames: the lines of velodyne_points/timestamps.txt, else the
    OXTS timestamps, else the number of scan files. Parts a drive lacks are listed in `missing`;
    asking for one raises DriveError with the reason.
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        if not self.path.is_dir():
            raise DriveError(f"{self.path} is not a drive folder")
        self._scan_dir = self.path / SCAN_DIR / "data"
        self._oxts_dir = self.path / OXTS_DIR / "data"
        self._scan_times = _read_timestamps(self.path / SCAN_DIR / "timestamps.txt")
        self._oxts_times = _read_timestamps(self.path / OXTS_DIR / "timestamps.txt")
        self.bad_frames: dict[int, str] = {}
        self._oxts: np.ndarray | None = None

        if self._scan_times is not None:
            self._len = len(self._scan_times)
        elif self._oxts_times is not None:
            self._len = len(self._oxts_times)
        elif self._scan_dir.is_dir():
            self._len = len(list(self._scan_dir.glob("*.bin")))
        elif self._oxts_dir.is_dir():
            self._len = len(list(self._oxts_dir.glob("*.txt")))
        else:
            raise DriveError(f"{self.path} has neither velodyne_points nor oxts")

        self.missing = [
            part
            for part, present in (
                ("scans (velodyne_points/data)", self._scan_dir.is_dir()),
                ("OXTS (oxts/data)", self._oxts_dir.is_dir()),
                ("timestamps", self._scan_times is not None or self._oxts_times is not None),
            )
            if not present
        ]
        if self.missing:
            log.info("drive %s has no %s", self.path, ", ".join(self.missing))

    def __len__(self) -> int:
        return self._len

    def __repr__(self) -> str:
        return f"Drive({str(self.path)!r}, frames={len(self)})"

    @property
    def name(self) -> str:
        return self.path.name

    @property
    def has_scans(self) -> bool:
        return self._scan_dir.is_dir()

    @property
    def has_oxts(self) -> bool:
        return self._oxts_dir.is_dir()

    @property
    def timestamps(self) -> np.ndarray:
        """Per-frame time in seconds (scan times; OXTS times where a drive has no scan times)."""
        times = self._scan_times if self._scan_times is not None else self._oxts_times
        if times is None:
            raise DriveError(f"{self.path} has no timestamps.txt (neither velodyne_points nor oxts)")
        return times[: len(self)]

    @property
    def oxts_timestamps(self) -> np.ndarray:
        """Per-frame OXTS packet time in seconds (falls back to `timestamps`)."""
        times = self._oxts_times if self._oxts_times is not None else self.timestamps
        if len(times) < len(self):
            raise DriveError(f"{self.path}: {len(times)} OXTS timestamps for {len(self)} frames")
        return times[: len(self)]

    @property
    def oxts(self) -> np.ndarray:
        """Structured array [len] with the 30 OXTS_FIELDS; rows of bad frames are NaN (see bad_frames)."""
        if self._oxts is None:
            if not self.has_oxts:
                raise DriveError(f"{self.path} has no OXTS (oxts/data missing)")
            rows = np.full(len(self), np.nan, dtype=OXTS_DTYPE)
            for i in range(len(self)):
                try:
                    rows[i] = self._read_oxts(i)
                except BadFrameError as err:
                    self.report(err)
            self._oxts = rows
        return self._oxts

    def _read_oxts(self, i: int) -> np.void:
        path = self._oxts_dir / f"{i:010d}.txt"
        if not path.exists():
            raise BadFrameError(i, f"OXTS file {path.name} missing")
        try:
            text = path.read_text()
        except (OSError, UnicodeDecodeError) as err:
            raise BadFrameError(i, f"OXTS file {path.name} {_unreadable(err)}") from None
        try:
            return parse_oxts_line(text, i)
        except BadFrameError as err:
            raise BadFrameError(i, f"OXTS file {path.name}: {err.reason}") from None

    def scan(self, i: int) -> np.ndarray:
        """The scan of frame i as float32 [N, 4]; BadFrameError if it is missing or corrupt."""
        if not self.has_scans:
            raise DriveError(f"{self.path} has no scans (velodyne_points/data missing)")
        if not 0 <= i < len(self):
            raise IndexError(f"frame {i} out of range for {len(self)} frames")
        return read_scan(self._scan_dir / f"{i:010d}.bin", i)

    def frames(self, indices: Sequence[int] | None = None) -> Iterator[Frame]:
        """Yield the usable frames (scan and OXTS both good), reporting and skipping bad ones."""
        oxts, times = self.oxts, self.timestamps
        for i in range(len(self)) if indices is None else indices:
            if i in self.bad_frames:
                continue
            try:
                scan = self.scan(i)
            except BadFrameError as err:
                self.report(err)
                continue
            yield Frame(i, float(times[i]), scan, oxts[i])

    def report(self, err: BadFrameError) -> None:
        """Record a bad frame (also for checks made downstream) and log it; it is skipped from now on."""
        self.bad_frames[err.index] = err.reason
        log.warning("%s: skipping %s", self.path.name, err)

    @property
    def map_path(self) -> Path | None:
        """The drive's map.osm, or None when it has none."""
        path = self.path / "map.osm"
        return path if path.exists() else None

    @property
    def route(self) -> np.ndarray | None:
        """The route as float64 [R, 2] (lat, lon) waypoints, or None when the drive has none."""
        path = self.path / "route.json"
        if not path.exists():
            return None
        try:
            route = np.asarray(json.loads(path.read_text())["latlon"], dtype=np.float64)
        except (KeyError, TypeError, ValueError) as err:
            raise DriveError(f"{path}: expected {{'latlon': [[lat, lon], ...]}} ({err})") from None
        if route.ndim != 2 or route.shape[1] != 2 or len(route) < 2:
            raise DriveError(f"{path}: a route needs at least two [lat, lon] waypoints, got shape {route.shape}")
        return route

    @property
    def maneuvers(self) -> list[str] | None:
        """One maneuver label per frame (MANEUVERS), or None when the drive has no maneuvers.txt."""
        path = self.path / "maneuvers.txt"
        if not path.exists():
            return None
        labels = _read_text(path).split("\n")[:-1][: len(self)]
        unknown = sorted(set(labels) - set(MANEUVERS))
        if unknown:
            raise DriveError(f"{path}: unknown maneuver labels {unknown}; expected {MANEUVERS}")
        if len(labels) < len(self):
            raise DriveError(f"{path}: {len(labels)} labels for {len(self)} frames")
        return labels


# ---------------------------------------------------------------------------- writing


def _append_line(path: Path, line: str) -> None:
    # One small write per line: a kill leaves at most an unterminated tail, which readers ignore.
    with open(path, "a") as f:
        f.write(line + "\n")


def format_oxts(values: np.void | Sequence[float]) -> str:
    """An OXTS record (or 30 numbers in OXTS_FIELDS order) -> one line of text, exact repr."""
    numbers = [float(v) for v in (values.tolist() if isinstance(values, np.void) else values)]
    if len(numbers) != len(OXTS_FIELDS):
        raise ValueError(f"an OXTS record has {len(OXTS_FIELDS)} values, got {len(numbers)}")
    return " ".join(repr(v) for v in numbers)


class DriveWriter:
    """Write a drive frame by frame; each frame is committed atomically.

    Scan and OXTS files are written to a temporary name and renamed; the frame becomes part of
    the drive when its scan timestamp line is appended, last. A writer killed at any point leaves
    a drive whose frames are a readable prefix of what was written.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        map_osm: str | os.PathLike | None = None,
        route_latlon: np.ndarray | Sequence[Sequence[float]] | None = None,
    ) -> None:
        self.path = Path(path)
        if (self.path / SCAN_DIR / "timestamps.txt").exists():
            raise DriveError(f"{self.path} already holds a drive; not overwriting")
        for sub in (SCAN_DIR / "data", OXTS_DIR / "data"):
            (self.path / sub).mkdir(parents=True, exist_ok=True)
        if map_osm is not None:
            write_atomic(self.path / "map.osm", Path(map_osm).read_bytes())
        if route_latlon is not None:
            self.write_route(route_latlon)
        self._count = 0
        self._with_maneuvers = False

    def __enter__(self) -> DriveWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        pass  # every frame is already committed

    def __len__(self) -> int:
        return self._count

    def write_route(self, route_latlon: np.ndarray | Sequence[Sequence[float]]) -> None:
        """Write route.json from [R, 2] (lat, lon) waypoints."""
        route = np.asarray(route_latlon, dtype=np.float64)
        if route.ndim != 2 or route.shape[1] != 2 or len(route) < 2 or not np.isfinite(route).all():
            raise ValueError(f"a route is [R >= 2, 2] finite (lat, lon), got shape {route.shape}")
        write_atomic(self.path / "route.json", json.dumps({"latlon": route.tolist()}).encode())

    def write_frame(
        self,
        scan: np.ndarray,
        oxts: np.void | Sequence[float],
        timestamp: float,
        oxts_timestamp: float | None = None,
        maneuver: str | None = None,
    ) -> int:
        """Append one frame: scan [N, 4] (finite), 30 OXTS values, time in seconds. Returns its index."""
        scan = np.ascontiguousarray(scan, dtype=np.float32)
        if scan.ndim != 2 or scan.shape[1] != 4:
            raise ValueError(f"a scan is [N, 4] (x y z reflectance), got shape {scan.shape}")
        if not np.isfinite(scan).all():
            raise ValueError("a scan must hold finite values only; drop non-finite points first")
        if maneuver is not None and maneuver not in MANEUVERS:
            raise ValueError(f"maneuver {maneuver!r} is not one of {MANEUVERS}")
        if self._count and (maneuver is not None) != self._with_maneuvers:
            raise ValueError("give a maneuver for every frame of a drive or for none")
        self._with_maneuvers = maneuver is not None
        i = self._count
        write_atomic(self.path / SCAN_DIR / "data" / f"{i:010d}.bin", scan.tobytes())
        write_atomic(self.path / OXTS_DIR / "data" / f"{i:010d}.txt", (format_oxts(oxts) + "\n").encode())
        if maneuver is not None:
            _append_line(self.path / "maneuvers.txt", maneuver)
        _append_line(self.path / OXTS_DIR / "timestamps.txt", format_timestamp(timestamp if oxts_timestamp is None else oxts_timestamp))
        _append_line(self.path / SCAN_DIR / "timestamps.txt", format_timestamp(timestamp))
        self._count += 1
        return i
