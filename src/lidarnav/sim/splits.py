"""Towns by name, and the two evaluation splits: defined here once, for every command.

A town is named as one of:
  train-<i>   procedural training town i (`lidarnav simulate --town <i>` drives it)
  dev-<i>     procedural dev town i
  track       the test track (a dev town: the intersection models were chosen on it)
  test-<i>    procedural held-out test town i, of street layout `town.test_layout(i)`
  krems, West-Oakland, andorra, monaco, north-bayreuth, moscow
              real OpenStreetMap extracts, cropped to the `REAL_HALF_M` square about their densest
              junctions (`real_centre`); the files are looked for in `osm_dir()`
  PATH        an OSM file of the user's (.osm, .osm.gz, .osm.bz2, .osm.pbf), as it is

The splits: `dev` holds the towns on which every model, checkpoint, setting and threshold is
chosen (the validation caches that pick `best.pt` are simulated there too); `test` holds towns of
seed streams and extracts that nothing else touches, and only reports. Training drives come from
the `train-<i>` stream.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

OSM_SUFFIXES = (".osm", ".osm.gz", ".osm.bz2", ".osm.pbf")
REAL_TOWNS = {  # name -> file in osm_dir()
    "krems": "krems.osm.gz", "West-Oakland": "West-Oakland.osm.bz2", "andorra": "andorra.osm.gz",
    "monaco": "monaco.osm.gz", "north-bayreuth": "north-bayreuth.osm.gz", "moscow": "moscow.osm.gz",
}
REAL_HALF_M = 450.0  # a real town is the 900 m square about its densest junctions
TEST_TOWNS = 6
SPLITS = {
    "dev": ("dev-0", "dev-1", "dev-2", "track", "krems", "West-Oakland", "andorra"),
    "test": tuple(f"test-{i}" for i in range(TEST_TOWNS)) + ("monaco", "north-bayreuth", "moscow"),
}
OSM_DIR_ENV = "LIDARNAV_OSM_DIR"
_PROCEDURAL = ("train", "dev", "test")


def osm_dir() -> Path:
    """Where the real extracts are: $LIDARNAV_OSM_DIR, else ../shared/data/osm beside the repository."""
    if os.environ.get(OSM_DIR_ENV):
        return Path(os.environ[OSM_DIR_ENV])
    return Path(__file__).resolve().parents[3].parent / "shared" / "data" / "osm"


def split_of(town: str) -> str | None:
    """"dev", "test" or None (a training town or a file of the user's) for a town name; a real
    extract's file, wherever it lies, is of its extract's split."""
    extract = {file: name for name, file in REAL_TOWNS.items()}.get(Path(town).name, town)
    for split, towns in SPLITS.items():
        if extract in towns or extract.startswith(f"{split}-"):
            return split
    return None


def split_towns(split: str) -> tuple[str, ...]:
    """The towns of a split ("dev" or "test")."""
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; choose from {', '.join(SPLITS)}")
    return SPLITS[split]


def check_town(town: str) -> str:
    """`town` if it names a town (see the module docstring), else a ValueError saying what does."""
    if town == "track" or town in REAL_TOWNS or town.endswith(OSM_SUFFIXES):
        return town
    kind, dash, index = town.partition("-")
    if dash and kind in _PROCEDURAL and index.isdigit():
        return town
    raise ValueError(f"unknown town {town!r}: name train-<i>, dev-<i>, test-<i>, track, one of "
                     f"{', '.join(REAL_TOWNS)}, or an OSM file ({', '.join(OSM_SUFFIXES)})")


def real_centre(path: str | os.PathLike, half_m: float = REAL_HALF_M, step_m: float = 50.0) -> tuple[float, float]:
    """(lat, lon) of the centre of the 2 `half_m` m square holding the most junctions (nodes of three
    or more streets in the drivable core) of an OSM file; of candidate centres on a `step_m` grid,
    ties going to the one nearest the file's centre. A rule, so that no town's part was chosen."""
    from lidarnav.data.osm import read_osm
    from lidarnav.sim.route import drivable_core

    net = read_osm(path)
    core = drivable_core(net.graph())
    xy = np.array([(core.nodes[n]["x"], core.nodes[n]["y"]) for n in core if core.degree(n) >= 3])
    if len(xy) == 0:
        raise ValueError(f"{path} has no junction")
    lo, hi = xy.min(0), xy.max(0)
    gx, gy = np.meshgrid(np.arange(lo[0], hi[0] + step_m, step_m), np.arange(lo[1], hi[1] + step_m, step_m))
    centres = np.column_stack([gx.ravel(), gy.ravel()])
    counts = np.zeros(len(centres), dtype=int)
    for chunk in range(0, len(centres), 2048):
        c = centres[chunk:chunk + 2048]
        counts[chunk:chunk + 2048] = (np.abs(xy[None] - c[:, None]).max(axis=2) <= half_m).sum(axis=1)
    best = np.flatnonzero(counts == counts.max())
    x, y = centres[best[np.argmin(np.hypot(*centres[best].T))]]
    lat, lon = net.projection.to_latlon(x, y)
    return float(lat), float(lon)


def write_town(town: str, folder: str | os.PathLike) -> Path:
    """The named town as an OSM file: a file of the user's as it is, any other generated (or
    cropped) into `folder` once, as <name>.osm."""
    from lidarnav.data.osm import crop_osm
    from lidarnav.sim import town as procedural

    check_town(town)
    if town.endswith(OSM_SUFFIXES) and town not in REAL_TOWNS:
        if not Path(town).is_file():
            raise FileNotFoundError(f"town file {town} does not exist")
        return Path(town)
    out = Path(folder) / f"{town}.osm"
    if out.exists():
        return out
    out.parent.mkdir(parents=True, exist_ok=True)
    if town in REAL_TOWNS:
        source = osm_dir() / REAL_TOWNS[town]
        if not source.is_file():
            raise FileNotFoundError(f"real town {town!r} needs {REAL_TOWNS[town]} in {source.parent} "
                                    f"(set {OSM_DIR_ENV} to the folder that holds it)")
        return crop_osm(source, out, real_centre(source), REAL_HALF_M)
    if town == "track":
        return procedural.test_track(out)
    kind, _, index = town.partition("-")
    return {"train": procedural.train_town, "dev": procedural.dev_town, "test": procedural.test_town}[kind](int(index), out)
