"""The web viewer with millions of points: runs the browser test
``tests/integration/test_web_app.py::test_the_viewer_opens_millions_of_points`` (Debian's
Chromium, software WebGL; a PLY loaded whole and a COPC streamed) and renders the figures it
leaves in ``PIRQA_WEB_BENCH_OUT``."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main(out: str) -> None:
    raw = Path(out).with_suffix(".raw.json")
    raw.unlink(missing_ok=True)
    env = {**os.environ, "PIRQA_WEB_BENCH_OUT": str(raw)}
    subprocess.run([sys.executable, "-m", "pytest", "-q", "-s", "-p", "no:cacheprovider",
                    "tests/integration/test_web_app.py", "-k", "millions"],
                   cwd=ROOT, env=env, check=True)
    r = json.loads(raw.read_text())
    md = [f"Result page of a job whose `completed.ply` holds {r['points']:,} points "
          f"({r['ply_mb']:.0f} MB), in Chromium with software WebGL (SwiftShader), on the "
          "machine's CPUs:", "",
          "| measure | value |", "|---|---|",
          f"| page load to the first frame (download, parse, upload, draw) | {r['load_s']:.1f} s |",
          f"| full cloud, frame time (median of {r['full_frames']}) | {r['full_ms']:.0f} ms |",
          f"| level-of-detail copy while moving ({r['lod_points']:,} points), frame time "
          f"(median of {r['lod_frames']}) | {r['lod_ms']:.0f} ms |",
          f"| a control answered (colour mode switch) | {r['answer_s']:.2f} s |", "",
          "Frames are drawn on demand only, so the page stays usable while a slow full frame "
          "is drawn; the moving copy's size is calibrated on the first full frames (about "
          "40 ms a frame, 20 k to 500 k points)."]
    copc = Path(f"{raw}.copc")
    if copc.exists():
        c = json.loads(copc.read_text())
        md += ["", f"The same {c['points']:,} points as `completed.copc.laz` ({c['ply_mb']:.0f} "
               "MB, what the inferencer writes beside completed.laz), streamed by the viewer "
               "with range requests, root level first, decoded by laz-perf (WebAssembly):", "",
               "| measure | value |", "|---|---|",
               f"| first view (header, hierarchy, the first 100 k points decoded and drawn) | "
               f"{c['first_view_s']:.1f} s |",
               f"| page load to the last frame's status (every node decoded, two timed full "
               f"frames) | {c['load_s']:.1f} s |",
               f"| full cloud, frame time (median of {c['full_frames']}) | {c['full_ms']:.0f} ms |",
               f"| level-of-detail prefix while moving ({c['lod_points']:,} points), frame time "
               f"(median of {c['lod_frames']}) | {c['lod_ms']:.0f} ms |",
               f"| a control answered (colour mode switch) | {c['answer_s']:.2f} s |"]
        r = {**r, "copc": c}
    Path(out).write_text(json.dumps({**r, "markdown": "\n".join(md)}, indent=2))


if __name__ == "__main__":
    main(sys.argv[1])
