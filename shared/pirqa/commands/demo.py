"""``pirqa demo``: the whole service on one machine, driven through its HTTP API.

Starts the embedded stack (SQLite, a local folder as object store, a local broker and the
workers, all under the output folder), creates a team and a key, makes a synthetic eroded
wall, uploads it in parts, submits a ``complete`` job, follows its progress, downloads the
artifacts and says what they show. No servers and no downloads are needed.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path


def register(sub) -> None:
    p = sub.add_parser("demo", help="run the embedded service end to end on a synthetic wall")
    p.add_argument("--out-dir", default="demo-out", help="where everything goes")
    p.add_argument("--kind", default="wall", choices=("wall", "building", "tower"))
    p.add_argument("--seed", type=int, default=9001, help="a seed the shipped model never saw")
    p.add_argument("--guide-height", type=float, default=None,
                   help="target height in metres (default: the footprint's expected height)")
    p.add_argument("--timeout", type=float, default=1800.0)
    p.set_defaults(func=run)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _say(text: str) -> None:
    print(text, flush=True)


def run(args) -> int:
    from pirqa.client import PirqaClient
    from pirqa.io import write_cloud
    from pirqa.synth import make_structure

    out = Path(args.out_dir).resolve()
    out.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "PIRQA_DATA_DIR": str(out / "var")}
    for name in ("PIRQA_DATABASE_URL", "PIRQA_BROKER_URL", "PIRQA_S3_ENDPOINT"):
        env.pop(name, None)  # the embedded default: no servers
    cli = [sys.executable, "-m", "pirqa.cli"]

    def admin(*argv: str) -> str:
        r = subprocess.run([*cli, "admin", *argv], env=env, capture_output=True, text=True)
        if r.returncode != 0:
            raise SystemExit(f"pirqa admin {' '.join(argv)} failed: {r.stderr.strip()}")
        return r.stdout.strip().splitlines()[-1]

    _say(f"1/6 making a synthetic eroded {args.kind} (seed {args.seed})")
    sample = make_structure(args.kind, seed=args.seed)
    data = out / "input"
    data.mkdir(exist_ok=True)
    write_cloud(data / "input.ply", sample.input)
    write_cloud(data / "truth.ply", sample.truth)
    (data / "footprint.geojson").write_text(json.dumps(sample.footprint))

    port = _free_port()
    _say(f"2/6 starting the embedded stack on http://127.0.0.1:{port} (data in {out / 'var'})")
    log = open(out / "server.log", "w")  # noqa: SIM115 - closed in finally
    server = subprocess.Popen([*cli, "serve", "--host", "127.0.0.1", "--port", str(port)],
                              env=env, stdout=log, stderr=subprocess.STDOUT)
    try:
        base = f"http://127.0.0.1:{port}"
        import httpx

        for _ in range(240):
            try:
                if httpx.get(base + "/healthz", timeout=2).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            if server.poll() is not None:
                raise SystemExit(f"the server stopped; see {out / 'server.log'}")
            time.sleep(0.5)
        admin("create-team", f"demo-{port}")
        key = admin("create-key", "--team", f"demo-{port}", "--role", "member")
        _say("3/6 created a team and a member key")
        with PirqaClient(base, key) as api:
            site = api.create_site("Demo site (synthetic)", sample.input.crs or "EPSG:32718")
            props = sample.footprint["features"][0].get("properties", {})
            structure = api.create_structure(site["id"], f"synthetic {args.kind}",
                                             sample.footprint,
                                             expected_height_m=props.get("expected_height_m"))
            upload = api.upload_file(data / "input.ply")
            _say(f"4/6 uploaded {upload['size_bytes']:,} bytes in parts and committed them")
            params = {} if args.guide_height is None else {"guide_height": args.guide_height}
            job = api.submit_job("complete", structure["id"], upload["id"], params)
            _say(f"5/6 submitted complete job {job['id']}")

            def show(j: dict) -> None:
                _say(f"    {j['state']:<9} {j.get('stage') or '':<10} "
                     f"{100 * (j.get('progress') or 0):5.1f}%")

            final = api.wait_job(job["id"], timeout=args.timeout, on_update=show)
            if final["state"] != "succeeded":
                _say(f"the job {final['state']}: {final.get('error')}")
                return 1
            arts = api.artifacts(job["id"])
            target = out / "artifacts"
            for a in arts:
                api.download(a, target / a["name"])
        report = json.loads((target / "report.json").read_text())
        _say(f"6/6 downloaded {len(arts)} artifacts to {target}")
        _say("")
        _say("What they show:")
        _say(f"  completed.ply / completed.laz  {report['points_observed']:,} observed points, "
             f"unchanged, plus {report['points_synthesised']:,} restored ones; the property "
             f"'synthesised' (1 = restored by the model) keeps them apart")
        if "mesh_vertices" in report:
            _say(f"  mesh.ply / mesh.glb            Poisson mesh, {report['mesh_faces']:,} "
                 f"triangles; {report['mesh_synthesised_vertices']:,} of "
                 f"{report['mesh_vertices']:,} vertices lie on restored surface")
        _say("  before_after.png               MCOP colours: observed (missing in magenta), "
             "completed, and completed with restored pixels tinted cyan")
        _say("  input.mcop.npz / output.mcop.npz, previews-*.png   the MCOP images")
        _say("  input/truth.ply                the intact synthetic structure, to compare")
        return 0
    finally:
        server.terminate()
        try:
            server.wait(timeout=30)
        except subprocess.TimeoutExpired:
            server.kill()
        log.close()
