"""The NAVSIM sample (real on-disk formats plus the official code's values), copied per test.

``sample/`` beside this file is the project's copy of the NAVSIM sample, trimmed to what the
builder reads: the log pickle, its front-camera JPEGs, the Las Vegas GPKG map with the
version file, ``expected.json`` (values computed by the official navsim and nuplan-devkit
code) and its README (the format notes). ``READ_VLA_NAVSIM_SAMPLE`` points the tests at
another copy, e.g. the full one with all eight cameras and the lidar.
"""

from __future__ import annotations

import hashlib
import json
import os
import pickle
import shutil
from pathlib import Path

import pytest

pytest.importorskip("pyogrio")
pytest.importorskip("pyproj")

REPO = Path(__file__).resolve().parents[3]
SAMPLE = Path(os.environ.get("READ_VLA_NAVSIM_SAMPLE", Path(__file__).resolve().parent / "sample"))
LOG = "2021.07.21.09.37.03_veh-49_00471_00652"
SECOND_LOG = "2021.07.22.10.00.00_veh-49_00001_00030"  # sorts after LOG
LOCATION = "us-nv-las-vegas-strip"


def _require_sample() -> Path:
    if not (SAMPLE / "expected.json").is_file():
        pytest.skip(f"NAVSIM sample not found at {SAMPLE} (set READ_VLA_NAVSIM_SAMPLE)")
    return SAMPLE


@pytest.fixture(scope="session")
def expected() -> dict:
    return json.loads((_require_sample() / "expected.json").read_text())


def copy_sample(target: Path) -> Path:
    shutil.copytree(_require_sample(), target)
    for path in [target, *target.rglob("*")]:
        path.chmod(0o755 if path.is_dir() else 0o644)  # the shared copy is read-only
    return target


@pytest.fixture
def sample(tmp_path) -> Path:
    """A writable copy of the sample: ROOT = the copy, MAPS = ROOT / "maps", split "mini"."""
    return copy_sample(tmp_path / "navsim")


def log_path(root: Path, name: str = LOG) -> Path:
    return root / "navsim_logs" / "mini" / f"{name}.pkl"


def read_frames(root: Path, name: str = LOG) -> list[dict]:
    from read_vla.data.navsim import load_log

    return load_log(log_path(root, name))


def add_log(root: Path, frames: list[dict], name: str = SECOND_LOG) -> Path:
    """Write ``frames`` as another log of the copy, with fresh tokens (camera files shared)."""
    renamed = []
    for frame in frames:
        token = hashlib.sha1(f"{name}/{frame['token']}".encode()).hexdigest()[:16]
        frame = dict(frame, log_name=name, token=token)
        renamed.append(frame)
    path = log_path(root, name)
    path.write_bytes(pickle.dumps(renamed, protocol=4))
    return path
