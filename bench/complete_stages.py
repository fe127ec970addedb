"""`pirqa complete` end to end, per stage, with peak memory (issue 13; issue 11's 10 minutes).

For each size a synthetic building of that many points (``pirqa synth``, binary PLY) is
completed by ``pirqa complete`` in a fresh process, as a user runs it, once without the site
adaptation (``--adapt-minutes 0``; issue 13's targets: 2 min at 2 M points, 10 min at 15 M,
peak under 8 GB) and, where asked, with the default adaptation (issue 11: a 2 M-point
structure under 10 minutes). The stages come from the run's ``report.json`` (read, crop,
project, adapt, inpaint, reproject, mesh, write); "start" is the rest of the whole command
(interpreter, imports, the model's load). Peak memory is the process's maximum resident set
(``wait4``), as the kernel counts it.

    python bench/complete_stages.py [--points 2000000 15000000] [--adapt 2000000] \
        [--json out.json] [--markdown out.md]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
STAGES = ("read", "crop", "project", "adapt", "inpaint", "reproject", "mesh", "write")


def _timed(argv: list[str], env: dict[str, str]) -> tuple[float, float, int, str]:
    """Wall seconds, peak RSS (MiB), exit code and stderr tail of one fresh process."""
    # the integration suite's spawn: the command dies with this process, even killed with -9
    sys.path.insert(0, str(REPO / "tests" / "integration"))
    from fixtures_services import spawn

    t = time.perf_counter()
    with tempfile.TemporaryFile() as err:
        proc = spawn(argv, env=env, stdout=subprocess.DEVNULL, stderr=err)
        _, status, usage = os.wait4(proc.pid, 0)
        proc.returncode = os.waitstatus_to_exitcode(status)
        err.seek(0)
        tail = err.read().decode(errors="replace")[-2000:]
    return time.perf_counter() - t, usage.ru_maxrss / 1024, proc.returncode, tail


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser()
    ap.add_argument("--points", type=int, nargs="+", default=[2_000_000, 15_000_000])
    ap.add_argument("--adapt", type=int, nargs="*", default=[2_000_000],
                    help="sizes also run with the default adaptation")
    ap.add_argument("--json")
    ap.add_argument("--markdown")
    args = ap.parse_args(argv)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO / "shared"), str(REPO)])}
    pirqa = [sys.executable, "-m", "pirqa.cli"]
    runs = []
    with tempfile.TemporaryDirectory(prefix="pirqa-stages-") as d:
        for n in args.points:
            src = Path(d, f"b{n}")
            subprocess.run([*pirqa, "synth", "--kind", "building", "--seed", "11", "--points",
                            str(n), "--out-dir", str(src)], env=env, check=True,
                           stdout=subprocess.DEVNULL)
            for adapt in ([0, None] if n in args.adapt else [0]):
                out = Path(d, f"out{n}-{adapt}")
                cmd = [*pirqa, "complete", str(src / "input.ply"), "--footprint",
                       str(src / "footprint.geojson"), "--out-dir", str(out)]
                if adapt is not None:
                    cmd += ["--adapt-minutes", str(adapt)]
                load = os.getloadavg()[0]
                wall, peak, code, tail = _timed(cmd, env)
                row: dict = {"points": n, "adapt": "default" if adapt is None else "off",
                             "wall_s": round(wall, 1), "peak_rss_mib": round(peak),
                             "exit": code, "load_1min_at_start": load}
                if code == 0:
                    report = json.loads((out / "report.json").read_text())
                    stages = report["timings_s"]
                    row.update(stages={k: stages[k] for k in STAGES if k in stages},
                               start_s=round(wall - sum(stages.values()), 1),
                               points_observed=report["points_observed"],
                               points_out=report["points_out"],
                               image=report["image_size"],
                               adaptation=report.get("adaptation"))
                else:
                    row["error"] = tail
                runs.append(row)
                print(json.dumps(row), flush=True)
    head = ("| points | observed | adaptation | whole | start | " + " | ".join(STAGES)
            + " | peak RSS |")
    lines = [head, "|" + "---:|" * (len(STAGES) + 6)]
    for r in runs:
        st = r.get("stages", {})
        cells = " | ".join(f"{st[k]:.1f}" if k in st else "-" for k in STAGES)
        lines.append(f"| {r['points']:,} | {r.get('points_observed', 0):,} | {r['adapt']} | "
                     f"{r['wall_s']:.0f} s | "
                     f"{r.get('start_s', float('nan')):.1f} | {cells} | "
                     f"{r['peak_rss_mib'] / 1024:.2f} GiB |")
    text = "\n".join(lines)
    print(text)
    report_out = {"runs": runs, "markdown": text}
    if args.json:
        Path(args.json).write_text(json.dumps(report_out, indent=1))
    if args.markdown:
        Path(args.markdown).write_text(text + "\n")
    return report_out


if __name__ == "__main__":
    main()
    sys.exit(0)
