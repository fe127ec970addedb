"""``pirqa warmup`` leaves nothing for a fresh process to compile (issue 13, item 4).

A fresh Numba cache folder (``NUMBA_CACHE_DIR``, as the images set it): ``pirqa warmup``
compiles the kernels into it; a second warm-up compiles nothing; then the commands a worker
runs, each in a fresh process as a user runs them (``project`` of PLY with and without the
footprint's ground and height, of LAS, ``reproject``, ``index``, ``project`` of COPC), add no
file to the cache and change none: every kernel they call was loaded, not compiled.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from pirqa.warmup import cache_files

pytestmark = pytest.mark.integration

REPO = Path(__file__).resolve().parents[2]


def _pirqa(env: dict[str, str], *args: str) -> str:
    done = subprocess.run([sys.executable, "-m", "pirqa.cli", *args], env=env, text=True,
                          capture_output=True, timeout=600)
    assert done.returncode == 0, done.stderr
    return done.stdout


def test_after_warmup_a_fresh_process_compiles_nothing(tmp_path: Path) -> None:
    cache = tmp_path / "numba-cache"
    env = {**os.environ, "NUMBA_CACHE_DIR": str(cache),
           "PYTHONPATH": os.pathsep.join([str(REPO / "shared"), str(REPO)])}
    first = _pirqa(env, "warmup")
    compiled = int(re.search(r"(\d+) kernel signatures compiled", first).group(1))
    assert compiled >= 8, first  # a fresh cache: everything compiled
    assert " 0 kernel signatures compiled" in _pirqa(env, "warmup")
    before = cache_files(cache)
    assert before

    d = tmp_path / "work"
    _pirqa(env, "synth", "--kind", "building", "--seed", "5", "--points", "20000",
           "--out-dir", str(d / "b"))
    doc = json.loads((d / "b" / "footprint.geojson").read_text())
    for feature in doc["features"]:
        feature["properties"] = {}
    (d / "bare.geojson").write_text(json.dumps(doc))
    _pirqa(env, "project", str(d / "b" / "input.ply"), "--footprint", str(d / "bare.geojson"),
           "--out", str(d / "b.npz"))
    _pirqa(env, "reproject", str(d / "b.npz"), "--out", str(d / "b.las"))
    _pirqa(env, "project", str(d / "b.las"), "--footprint",
           str(d / "b" / "footprint.geojson"), "--out", str(d / "b-las.npz"))
    _pirqa(env, "index", str(d / "b.las"), "--out", str(d / "b.copc.laz"))
    _pirqa(env, "project", str(d / "b.copc.laz"), "--footprint",
           str(d / "b" / "footprint.geojson"), "--out", str(d / "b-copc.npz"))
    assert cache_files(cache) == before  # nothing compiled: no new or rewritten cache file
