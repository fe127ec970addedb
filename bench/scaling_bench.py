"""Workers that scale out: 20 projection jobs through 1, then 2, projector processes.

The real services: a fresh PostgreSQL database, a locked Redis database as the broker, a
SeaweedFS S3 server, and ``pirqa worker --queues projection`` processes (Celery, prefetch 1,
late acknowledgement), the jobs submitted the way the API submits them. The throughput is
jobs finished per minute from the first submit to the last job's end; each worker count
gets the same 20 jobs of the same structure (a 4 m wall).

Usage: python bench/scaling_bench.py [--jobs 20] [--workers 1,2] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
import uuid
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT / "tests" / "integration"), str(ROOT / "shared"), str(ROOT)]


def run(jobs: int, worker_counts: list[int]) -> dict:
    import fixtures_services as fx
    from sqlalchemy import select
    from sqlalchemy.orm import Session

    import pirqa.queue as q
    from pirqa.db import Job, init_db, make_engine
    from pirqa.jobs import create_job, mark_enqueued

    tmp = Path(tempfile.mkdtemp(prefix="pirqa-scaling-"))
    s3 = fx.start_seaweedfs(tmp / "s3")
    database_url = fx.create_database("pirqa_scale")
    init_db(database_url)
    token = uuid.uuid4().hex
    redis_db = fx.lock_redis_db(token)
    broker = f"redis://{fx.REDIS_HOST}:{fx.REDIS_PORT}/{redis_db}"
    env = fx.run_env(tmp, s3, database_url, broker)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT / "shared"), str(ROOT)])  # this checkout
    stack = fx.Stack(root=tmp, env=env, s3=s3, database_url=database_url, broker_url=broker)
    procs: list = []
    engine = make_engine(database_url)
    results: dict = {"jobs": jobs, "runs": {}}
    try:
        q.configure(stack.settings())
        cloud = tmp / "wall.ply"
        seeded = fx.seed_projection_input(stack, cloud, fx.write_wall(cloud, length=4.0))
        # a first job fills Numba's on-disk cache, so neither count pays the compilation
        # (each fresh worker still loads the cached kernels on its first job)
        for n in [1, *worker_counts]:
            warm = n == 1 and "warm" not in results
            count = 1 if warm else jobs
            procs = []
            for i in range(n):
                argv = [sys.executable, "-m", "pirqa.cli", "worker", "--queues", "projection",
                        "--hostname", f"projection{i}-{uuid.uuid4().hex[:6]}@bench",
                        "--loglevel", "INFO", "--metrics-port", str(fx.free_port())]
                log = tmp / f"projection-{n}-{i}.log"
                procs.append(fx.Proc(f"projection{i}", argv, log).start(stack.env))
            for p in procs:
                fx.wait_for(lambda p=p: b" ready." in p.log.read_bytes(), timeout=180,
                            interval=0.5, what="a projection worker to start")
            ids = []
            t = time.perf_counter()
            with Session(engine) as session:
                for _ in range(count):
                    job = create_job(session, team_id=seeded.team_id, kind="project",
                                     structure_id=seeded.structure_id,
                                     upload_id=seeded.upload_id, params={})
                    mark_enqueued(session, job.id, task_id=q.enqueue_job(job.id, "project"))
                    ids.append(job.id)

            def states(ids=ids):
                with Session(engine) as session:
                    rows = session.scalars(select(Job).where(Job.id.in_(ids))).all()
                    return [r.state for r in rows]

            fx.wait_for(lambda states=states: all(s in ("succeeded", "failed")
                                                  for s in states()),
                        timeout=1800, interval=0.5, what="the jobs to finish")
            seconds = time.perf_counter() - t
            done = states()
            for p in procs:
                p.stop()
            if warm:
                results["warm"] = {"first_job_s": seconds, "state": done[0]}
                continue
            results["runs"][str(n)] = {
                "seconds": seconds, "jobs_per_minute": 60 * jobs / seconds,
                "succeeded": done.count("succeeded"), "failed": done.count("failed")}
        one, two = (results["runs"].get(str(k)) for k in (1, 2))
        if one and two:
            results["throughput_ratio_2_vs_1"] = two["jobs_per_minute"] / one["jobs_per_minute"]
    finally:
        for p in procs:
            p.stop()
        engine.dispose()
        fx.stop_process(s3.proc, timeout=2)
        fx.drop_database(database_url)
        fx.unlock_redis_db(redis_db, token)
    results["cpus"] = os.cpu_count()
    results["load_average"] = os.getloadavg()
    results["date"] = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    return results


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser()
    ap.add_argument("--jobs", type=int, default=20)
    ap.add_argument("--workers", default="1,2")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv if isinstance(argv, list) else None)
    results = run(args.jobs, [int(v) for v in args.workers.split(",")])
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))
    print(json.dumps(results, indent=2))
    return results


if __name__ == "__main__":
    main()
