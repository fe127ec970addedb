"""pirqa.metrics: HTTP instrumentation by route template, queue depth, multiprocess mode."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

from fastapi import FastAPI
from fastapi.testclient import TestClient
from prometheus_client import REGISTRY

from pirqa import metrics


def _count(route: str, status: str, method: str = "GET") -> float:
    return REGISTRY.get_sample_value("pirqa_http_requests_total",
                                     {"method": method, "route": route, "status": status}) or 0


def test_requests_are_counted_by_route_template_not_by_path() -> None:
    app = FastAPI()

    @app.get("/v1/things/{thing_id}")
    def thing(thing_id: str) -> dict:
        return {"id": thing_id}

    metrics.instrument_app(app, queue_depth=lambda: {"projection": 4, "inference": 0})
    client = TestClient(app)
    ok, missing = _count("/v1/things/{thing_id}", "200"), _count("<unmatched>", "404")
    latency = REGISTRY.get_sample_value("pirqa_http_request_duration_seconds_count",
                                        {"method": "GET", "route": "/v1/things/{thing_id}"}) or 0
    for i in range(3):
        assert client.get(f"/v1/things/{i}").status_code == 200
    assert client.get("/no/such/route").status_code == 404
    assert _count("/v1/things/{thing_id}", "200") == ok + 3
    assert _count("<unmatched>", "404") == missing + 1
    assert REGISTRY.get_sample_value("pirqa_http_request_duration_seconds_count",
                                     {"method": "GET", "route": "/v1/things/{thing_id}"}) \
        == latency + 3
    assert _count("/v1/things/0", "200") == 0  # ids never become labels

    text = client.get("/metrics").text
    samples = metrics.parse_exposition(text)
    depth = {lab["queue"]: v for lab, v in samples["pirqa_queue_depth"]}
    assert depth == {"projection": 4.0, "inference": 0.0}
    assert any(lab["route"] == "/v1/things/{thing_id}"
               for lab, _ in samples["pirqa_http_requests_total"])


def test_an_existing_metrics_route_is_kept_and_a_broken_broker_does_not_break_scrapes() -> None:
    app = FastAPI()

    @app.get("/metrics")
    def own() -> dict:
        return {"own": True}

    metrics.instrument_app(app)
    assert TestClient(app).get("/metrics").json() == {"own": True}

    def broker_down() -> dict[str, int]:
        raise ConnectionError("redis is down")

    body, content_type = metrics.render_metrics(broker_down)
    assert content_type.startswith("text/plain")
    assert b"pirqa_queue_depth" in body  # the family, with no samples


def test_job_helpers_record_in_progress_duration_and_last_success() -> None:
    labels = {"kind": "complete"}
    before = REGISTRY.get_sample_value("pirqa_jobs_in_progress", labels) or 0
    metrics.job_started("complete")
    assert REGISTRY.get_sample_value("pirqa_jobs_in_progress", labels) == before + 1
    metrics.job_ended("complete", "succeeded", 12.5)
    assert REGISTRY.get_sample_value("pirqa_jobs_in_progress", labels) == before
    assert REGISTRY.get_sample_value("pirqa_job_duration_seconds_count",
                                     {"kind": "complete", "status": "succeeded"}) >= 1
    assert REGISTRY.get_sample_value("pirqa_job_last_success_timestamp_seconds", labels) > 0
    # a retried attempt is timed but is not a finished job
    finished = REGISTRY.get_sample_value("pirqa_jobs_finished_total",
                                         {"kind": "complete", "status": "retried"}) or 0
    metrics.job_started("complete")
    metrics.job_ended("complete", "retried", 1.0)
    assert (REGISTRY.get_sample_value("pirqa_jobs_finished_total",
                                      {"kind": "complete", "status": "retried"}) or 0) == finished


def test_job_duration_buckets_reach_hours() -> None:
    assert max(metrics.JOB_BUCKETS) >= 12 * 3600
    assert list(metrics.JOB_BUCKETS) == sorted(metrics.JOB_BUCKETS)


def test_multiprocess_values_are_summed_across_processes(tmp_path: Path) -> None:
    """Two processes (like two prefork children) write; a third scrapes the sum."""
    folder = tmp_path / "mp"
    env = {**os.environ, "PROMETHEUS_MULTIPROC_DIR": str(folder)}
    child = textwrap.dedent("""
        from pirqa import metrics
        metrics.POINTS_PROCESSED.labels("project").inc(1000)
        metrics.BYTES_MOVED.labels("download").inc(10)
        metrics.job_started("project")
    """)
    for _ in range(2):
        subprocess.run([sys.executable, "-c", child], env=env, check=True, timeout=60)
    scrape = textwrap.dedent("""
        from pirqa import metrics
        print(metrics.render_metrics(lambda: {"projection": 2})[0].decode())
    """)
    out = subprocess.run([sys.executable, "-c", scrape], env=env, check=True, timeout=60,
                         capture_output=True, text=True).stdout
    samples = metrics.parse_exposition(out)
    assert samples["pirqa_points_processed_total"] == [({"kind": "project"}, 2000.0)]
    assert samples["pirqa_bytes_moved_total"] == [({"direction": "download"}, 20.0)]
    assert samples["pirqa_queue_depth"] == [({"queue": "projection"}, 2.0)]
    assert samples["pirqa_jobs_in_progress"] == [({"kind": "project"}, 2.0)]
    # the writers have exited: once marked dead, their in-progress gauge no longer counts
    pids = {int(p.stem.rsplit("_", 1)[-1]) for p in folder.glob("gauge_livesum_*.db")}
    assert len(pids) == 2
    mark = "from pirqa import metrics\n" + "".join(f"metrics.mark_process_dead({p})\n"
                                                    for p in pids)
    subprocess.run([sys.executable, "-c", mark], env=env, check=True, timeout=60)
    out = subprocess.run([sys.executable, "-c", scrape], env=env, check=True, timeout=60,
                         capture_output=True, text=True).stdout
    live = metrics.parse_exposition(out).get("pirqa_jobs_in_progress", [])
    assert sum(v for _, v in live) == 0
