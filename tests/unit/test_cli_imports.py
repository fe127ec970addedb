"""Whole commands pay only for what they use: each runs here in a fresh interpreter, as a
user runs it, and the test reads which modules it loaded (``sys.modules`` at exit)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

# run pirqa's main() and print, as the last line, the sorted top-level modules it loaded
_PROBE = """
import json, sys
from pirqa.cli import main
try:
    code = main(sys.argv[1:])
except SystemExit as exc:  # --help exits through argparse
    code = exc.code
print(json.dumps({"code": code, "modules": sorted({m.split(".")[0] for m in sys.modules})}))
"""


def _run(*argv: str, cwd: Path) -> tuple[int, set[str], float]:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT / "shared"), str(ROOT)]),
           "OMP_NUM_THREADS": "1"}
    t = time.perf_counter()
    done = subprocess.run([sys.executable, "-c", _PROBE, *argv], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=300)
    seconds = time.perf_counter() - t
    assert done.returncode == 0, done.stderr
    report = json.loads(done.stdout.strip().splitlines()[-1])
    return report["code"], set(report["modules"]), seconds


@pytest.mark.parametrize("argv", [("--help",), ("project", "--help"), ("complete", "--help"),
                                  ("eval", "--help"), ("synth", "--help")])
def test_help_imports_neither_numpy_nor_torch(argv, tmp_path):
    code, modules, seconds = _run(*argv, cwd=tmp_path)
    assert code == 0
    assert not modules & {"numpy", "numba", "torch", "scipy", "laspy", "shapely"}, modules
    # the floor is the interpreter's own start; a loaded shared machine gets slack
    assert seconds < 2.0


def test_synth_project_reproject_never_import_torch(tmp_path):
    code, modules, _ = _run("synth", "--kind", "wall", "--seed", "3", "--points", "30000",
                            "--out-dir", str(tmp_path / "wall"), cwd=tmp_path)
    assert code == 0 and "torch" not in modules
    assert (tmp_path / "wall" / "input.ply").is_file()

    code, modules, _ = _run("project", str(tmp_path / "wall" / "input.ply"), "--footprint",
                            str(tmp_path / "wall" / "footprint.geojson"),
                            "--out", str(tmp_path / "wall.npz"), cwd=tmp_path)
    assert code == 0 and "torch" not in modules
    assert "numba" in modules  # the probe sees real imports: the kernel did load

    code, modules, _ = _run("reproject", str(tmp_path / "wall.npz"), "--out",
                            str(tmp_path / "back.ply"), cwd=tmp_path)
    assert code == 0 and "torch" not in modules
    assert (tmp_path / "back.ply").stat().st_size > 0


def test_cli_kinds_match_the_generator():
    from pirqa.commands.synth import KINDS
    from pirqa.synth import KINDS as GENERATOR_KINDS

    assert KINDS == GENERATOR_KINDS


def test_eval_defaults_are_the_harness_defaults():
    from pirqa.evaluation import baselines, harness

    assert harness.DEFAULT_METHODS == baselines.METHODS
    assert {"ours", "telea", "point"} <= set(baselines.METHODS)
    assert harness.DEFAULT_STEPS > 0 and harness.N_WINDOWS <= harness.PAPER_WINDOWS
