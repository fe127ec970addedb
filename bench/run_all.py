"""Run every benchmark and write BENCHMARKS.md (machine, date, results).

Each benchmark runs in its own process and leaves a JSON file; this script renders them.
Select some with ``--only mcop,api`` (names: mcop, whole, copc, model, api, eval, quality, soak,
web).
These machines are shared and noisy: the benchmarks compare side by side within one run and
report medians and ratios; absolute seconds are only indicative.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent


def _call(module: str, out: Path) -> list[str]:
    code = (f"import sys; sys.path.insert(0, {str(HERE)!r}); import {module}; "
            f"{module}.main({str(out)!r})")
    return [sys.executable, "-c", code]


BENCHES = {
    "mcop": ("MCOP core: read / project / reproject 15 M points vs Open3D",
             lambda out: [sys.executable, str(HERE / "mcop_bench.py"), "--json", str(out)]),
    "whole": ("Whole commands in fresh processes: pirqa project (15 M points) vs Open3D",
              lambda out: [sys.executable, str(HERE / "whole_commands.py"), "--json", str(out)]),
    "copc": ("One survey, many structures: pirqa index and a structure's bounds from COPC",
             lambda out: [sys.executable, str(HERE / "copc_bench.py"), "--json", str(out)]),
    "complete": ("pirqa complete per stage, with peak memory, up to 15 M observed points",
                 lambda out: [sys.executable, str(HERE / "complete_stages.py"), "--points",
                              "2000000", "5500000", "43000000", "--adapt", "2000000",
                              "--json", str(out)]),
    "model": ("Completion network: training speed, tiled inference, learning check",
              lambda out: [sys.executable, str(HERE / "model_bench.py"), "--json", str(out)]),
    "api": ("API load: 50 concurrent clients submitting and polling", lambda out:
            _call("api_load", out)),
    "eval": ("Evaluation protocol (paper §4.2) with baselines", lambda out:
             _call("eval_bench", out)),
    "quality": ("Restoration quality: shipped model and its training snapshots vs Telea, NS, "
                "PatchMatch, on the same held-out pixels",
                lambda out: [sys.executable, str(HERE / "quality_bench.py"), "--checkpoints",
                             str(ROOT / "shared/pirqa/models/pirqa-tiny-course.pt"),
                             str(ROOT / "shared/pirqa/models/pirqa-tiny-synth.pt"),
                             "--json", str(out)]),
    "soak": ("Soak: many teams, many jobs, a worker killed mid-way", lambda out:
             _call("soak", out)),
    "web": ("Web viewer: 5 M points in software WebGL", lambda out: _call("web_bench", out)),
}


def machine() -> str:
    mem = ""
    try:
        with open("/proc/meminfo") as f:
            kb = int(f.readline().split()[1])
        mem = f", {kb / 2**20:.0f} GiB RAM"
    except OSError:
        pass
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return f"{cpu}, {os.cpu_count()} cores{mem}, Linux {platform.release()}, " \
           f"Python {platform.python_version()}, no GPU"


def _render(value, depth=0) -> list[str]:
    if isinstance(value, dict):
        rows = [f"| {k} | {json.dumps(v) if not isinstance(v, float) else f'{v:.4g}'} |"
                for k, v in value.items() if not isinstance(v, dict | list)]
        lines = ["| key | value |", "|---|---|", *rows] if rows else []
        for k, v in value.items():
            if isinstance(v, dict):
                lines += ["", f"{'#' * min(6, 4 + depth)} {k}", "", *_render(v, depth + 1)]
        return lines
    return [f"    {json.dumps(value)}"]


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--only", default=",".join(BENCHES))
    ap.add_argument("--out", default=str(ROOT / "BENCHMARKS.md"))
    args = ap.parse_args()
    names = [n.strip() for n in args.only.split(",") if n.strip()]
    results_dir = ROOT / "bench" / "results"
    results_dir.mkdir(parents=True, exist_ok=True)
    sections = []
    ok = True
    for name in names:
        title, command = BENCHES[name]
        out = results_dir / f"{name}.json"
        print(f"== {name}: {title}", flush=True)
        t = time.perf_counter()
        proc = subprocess.run(command(out), cwd=ROOT)
        took = time.perf_counter() - t
        body = [f"## {title}", "", f"`{name}`: {took:.0f} s, exit {proc.returncode}", ""]
        if proc.returncode != 0 or not out.exists():
            ok = False
            body.append("**This benchmark failed; see its output above.**")
        else:
            data = json.loads(out.read_text())
            if isinstance(data, dict) and "markdown" in data:
                body.append(data["markdown"])
            else:
                body += _render(data)
        sections.append("\n".join(body))
    head = ["# Benchmarks", "",
            f"Machine: {machine()}.", f"Date: {dt.date.today().isoformat()}.",
            "Run with `make bench` (`python bench/run_all.py`); raw results in `bench/results/`.",
            "Shared, noisy machine: comparisons are side by side in one run (medians, ratios).",
            ""]
    Path(args.out).write_text("\n".join(head) + "\n\n".join(sections) + "\n")
    print(f"wrote {args.out}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
