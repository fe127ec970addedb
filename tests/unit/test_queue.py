"""pirqa.queue without servers: configuration, fault classes, the task base and the reconciler
on the embedded default (SQLite, local store, filesystem broker)."""

from __future__ import annotations

import random
import time
from datetime import timedelta
from pathlib import Path

import pytest
import urllib3.exceptions
from minio.error import S3Error, ServerError
from sqlalchemy import exc as sa_exc
from sqlalchemy import update
from sqlalchemy.orm import Session

import pirqa.queue as q
from pirqa import metrics
from pirqa.config import Settings
from pirqa.db import Job, Site, Structure, Team, Upload, init_db, make_engine, new_id, utcnow
from pirqa.errors import CloudReadError, PirqaInputError
from pirqa.jobs import cancel, create_job, get_job, list_artifacts, mark_enqueued
from pirqa.storage import store_from_settings, upload_key

REAL = Path("/work/shared/data/real")

# ----------------------------------------------------------------------------- configuration


def test_config_for_redis_has_the_reliability_settings() -> None:
    s = Settings.from_env({}, broker_url="redis://127.0.0.1:6379/3", visibility_timeout_s=7200,
                          task_soft_time_limit_s=3000, task_time_limit_s=3600)
    conf = q.celery_config(s)
    assert conf["broker_url"] == "redis://127.0.0.1:6379/3"
    assert conf["task_acks_late"] and conf["task_reject_on_worker_lost"]
    assert conf["worker_prefetch_multiplier"] == 1
    assert conf["task_soft_time_limit"] == 3000 and conf["task_time_limit"] == 3600
    # Redis must not hand a running job to another worker before the job's hard limit
    assert conf["broker_transport_options"]["visibility_timeout"] == 7200 > 3600
    assert conf["beat_schedule"]["reconcile-jobs"]["task"] == q.RECONCILE_TASK
    assert conf["beat_schedule"]["reconcile-jobs"]["options"]["queue"] == q.MAINTENANCE_QUEUE


def test_empty_broker_url_selects_the_filesystem_broker_under_data_dir(tmp_path: Path) -> None:
    s = Settings.from_env({}, data_dir=tmp_path)
    conf = q.celery_config(s)
    assert conf["broker_url"] == "filesystem://"
    opts = conf["broker_transport_options"]
    assert Path(opts["data_folder_in"]).is_relative_to(tmp_path)
    assert opts["data_folder_in"] == opts["data_folder_out"]


@pytest.mark.parametrize(("task", "queue"), [
    ("pirqa.projection.project", "projection"),
    ("pirqa.inference.device", "inference"),
    ("pirqa.training.device", "training"),
    (q.RECONCILE_TASK, "maintenance"),
])
def test_tasks_are_routed_by_name(task: str, queue: str, tmp_path: Path) -> None:
    q.configure(Settings.from_env({}, data_dir=tmp_path))
    assert q.app.amqp.router.route({}, task)["queue"].name == queue


def test_every_job_kind_task_is_registered() -> None:
    import services.inferencer.completion
    import services.projector.tasks
    import services.trainer.tasks  # noqa: F401 - the task modules of the three workers

    for kind, name in q.JOB_TASKS.items():
        assert name in q.app.tasks, kind
        assert isinstance(q.app.tasks[name], q.PirqaTask)
        assert q.app.tasks[name].acks_late and q.app.tasks[name].reject_on_worker_lost


def test_settings_survive_the_trip_to_a_child_process(tmp_path: Path) -> None:
    s = Settings.from_env({}, data_dir=tmp_path, s3_secure=True, job_max_attempts=5,
                          broker_url="redis://x:1/2")
    assert Settings.from_env(q.settings_env(s)) == s


# ------------------------------------------------------------------------ faults, back-off


class _Resp:
    def __init__(self, status: int) -> None:
        self.status = status


def _s3(code: str, status: int) -> S3Error:
    return S3Error(_Resp(status), code, "msg", "/r", "req", "host")


@pytest.mark.parametrize(("exc", "transient"), [
    (urllib3.exceptions.MaxRetryError(None, "/", "refused"), True),
    (urllib3.exceptions.ProtocolError("reset"), True),
    (sa_exc.OperationalError("select 1", {}, Exception("server closed")), True),
    (sa_exc.DisconnectionError("gone"), True),
    (ServerError("bad gateway", 502), True),
    (_s3("InternalError", 500), True),
    (_s3("SlowDown", 503), True),
    (ConnectionRefusedError(111, "refused"), True),
    (_s3("NoSuchKey", 404), False),
    (_s3("AccessDenied", 403), False),
    (sa_exc.IntegrityError("insert", {}, Exception("duplicate")), False),
    (PirqaInputError("bad cloud"), False),
    (CloudReadError("truncated", source="x.ply"), False),
    (ValueError("a bug"), False),
    (KeyError("k"), False),
])
def test_only_storage_and_database_faults_are_transient(exc: BaseException,
                                                         transient: bool) -> None:
    assert q.is_transient(exc) is transient


def test_wrapped_transient_cause_counts() -> None:
    try:
        try:
            raise urllib3.exceptions.NewConnectionError(None, "refused")
        except urllib3.exceptions.HTTPError as inner:
            raise RuntimeError("store failed") from inner
    except RuntimeError as outer:
        assert q.is_transient(outer)


def test_backoff_grows_exponentially_and_is_capped() -> None:
    rng = random.Random(0)
    for n in range(12):
        d = q.backoff_s(n, base=1.0, maximum=60.0, rng=rng)
        ceiling = min(60.0, 2.0 ** n)
        assert ceiling / 2 <= d <= ceiling
    assert max(q.backoff_s(30, maximum=60.0, rng=rng) for _ in range(50)) <= 60.0


# ------------------------------------------------------- the task base on the embedded default


@pytest.fixture
def embedded(tmp_path: Path):
    settings = Settings.from_env({}, data_dir=tmp_path / "var", secret_key="unit",
                                 job_max_attempts=3, job_lost_after_s=30)
    init_db(settings.database_url)
    q.configure(settings)
    engine = make_engine(settings.database_url)
    yield settings, engine
    engine.dispose()
    from pirqa.queue.app import _resources

    _resources.reset()


def _write_wall(path: Path) -> dict:
    import numpy as np

    from pirqa.cloud import PointCloud
    from pirqa.io import write_cloud

    rng = np.random.default_rng(1)
    s, z = np.meshgrid(np.arange(0, 3.0, 0.03), np.arange(0, 1.2, 0.03))
    faces = [np.column_stack([s.ravel(), np.full(s.size, y), z.ravel()]) for y in (-0.2, 0.2)]
    s2, w = np.meshgrid(np.arange(0, 3.0, 0.03), np.arange(-0.2, 0.2, 0.03))
    top = np.column_stack([s2.ravel(), w.ravel(), np.full(s2.size, 1.2)])
    xyz = np.concatenate([*faces, top]) + rng.uniform(-0.005, 0.005, (1, 3))
    origin = np.array([300000.0, 4000000.0, 100.0])
    write_cloud(path, PointCloud(xyz=xyz, origin=origin, colors=np.full((len(xyz), 3), 0.5)))
    return {"type": "FeatureCollection", "features": [{
        "type": "Feature", "properties": {},
        "geometry": {"type": "LineString",
                     "coordinates": [[origin[0], origin[1]], [origin[0] + 3.0, origin[1]]]}}]}


def _seed(settings: Settings, engine, cloud: Path, footprint: dict) -> dict[str, str]:
    store = store_from_settings(settings)
    with Session(engine) as session:
        team = Team(name=f"t-{new_id()[:8]}")
        session.add(team)
        session.flush()
        site = Site(team_id=team.id, name="s", crs="EPSG:32618", crs_wkt="")
        session.add(site)
        session.flush()
        st = Structure(team_id=team.id, site_id=site.id, name="w", footprint=footprint,
                       expected_height_m=1.2)
        session.add(st)
        uid = new_id()
        key = upload_key(team.id, uid, cloud.name)
        store.put_file(key, cloud)
        session.add(Upload(id=uid, team_id=team.id, filename=cloud.name, size_bytes=1,
                           sha256="0" * 64, part_size=1, state="committed", object_key=key))
        session.commit()
        return {"team_id": team.id, "structure_id": st.id, "upload_id": uid}


def _job(engine, seeded: dict[str, str], **kw) -> str:
    with Session(engine) as session:
        return create_job(session, kind="project", **seeded, **kw).id


def _state(engine, job_id: str) -> Job:
    with Session(engine, expire_on_commit=False) as session:
        job = get_job(session, job_id)
        session.expunge(job)
        return job


def _sample(name: str, labels: dict[str, str]) -> float:
    from prometheus_client import REGISTRY

    return REGISTRY.get_sample_value(name, labels) or 0.0


def test_projection_runs_in_the_task_base_and_reports_stages(embedded, tmp_path: Path) -> None:
    import services.projector.tasks as pt
    from pirqa.mcop import load_mcop

    settings, engine = embedded
    seeded = _seed(settings, engine, tmp_path / "wall.ply", _write_wall(tmp_path / "wall.ply"))
    job_id = _job(engine, seeded)
    before = _sample("pirqa_jobs_finished_total", {"kind": "project", "status": "succeeded"})
    result = pt.project.apply(args=[job_id]).get()
    assert result["outcome"] == "succeeded"
    job = _state(engine, job_id)
    assert (job.state, job.progress, job.attempts, job.error) == ("succeeded", 1.0, 1, None)
    with Session(engine) as session:
        arts = {a.name: a for a in list_artifacts(session, job_id)}
    assert set(arts) == {"mcop.npz", "preview-color.png", "preview-depth.png",
                         "preview-mask.png", "preview-rotation.png"}
    key = arts["mcop.npz"].object_key
    assert key == f"teams/{seeded['team_id']}/jobs/{job_id}/mcop.npz"
    store = store_from_settings(settings)
    import io

    image = load_mcop(io.BytesIO(store.get_bytes(key)))
    assert image.mask.mean() > 0.05
    assert arts["mcop.npz"].size_bytes == store.stat(key).size
    assert _sample("pirqa_jobs_finished_total",
                   {"kind": "project", "status": "succeeded"}) == before + 1
    for stage in ("download", "read", "crop", "project", "previews", "store"):
        assert _sample("pirqa_job_stage_duration_seconds_count",
                       {"kind": "project", "stage": stage}) >= 1


def test_rerun_overwrites_the_same_artifacts(embedded, tmp_path: Path) -> None:
    import services.projector.tasks as pt
    from pirqa.jobs import retry

    settings, engine = embedded
    seeded = _seed(settings, engine, tmp_path / "wall.ply", _write_wall(tmp_path / "wall.ply"))
    job_id = _job(engine, seeded)
    pt.project.apply(args=[job_id]).get()
    with Session(engine) as session:
        session.execute(update(Job).where(Job.id == job_id).values(state="failed",
                                                                    error="x"))
        session.commit()
        retry(session, job_id)
    assert pt.project.apply(args=[job_id]).get()["outcome"] == "succeeded"
    with Session(engine) as session:
        assert len(list_artifacts(session, job_id)) == 5
    keys = [o.key for o in store_from_settings(settings).list(
        f"teams/{seeded['team_id']}/jobs/{job_id}/")]
    assert len(keys) == 5


def test_the_worker_reads_the_params_with_the_submission_model(embedded,
                                                               tmp_path: Path) -> None:
    """A job whose params bypassed the API fails in the worker with the error the API's
    model gives: the same model (pirqa.params), no second validator."""
    import services.projector.tasks as pt
    from pirqa.params import parse_params

    settings, engine = embedded
    seeded = _seed(settings, engine, tmp_path / "wall.ply", _write_wall(tmp_path / "wall.ply"))
    for params in ({"pixel_size": 5}, {"guide": 2.0}, {"guide_height": "tall"}):
        job_id = _job(engine, seeded, params=params)
        assert pt.project.apply(args=[job_id]).get()["outcome"] == "failed"
        with pytest.raises(PirqaInputError) as err:
            parse_params("project", params)
        expected = f"{err.value.source}: {err.value.message}"
        assert _state(engine, job_id).error.rstrip(".") == expected.rstrip(".")
    ok = _job(engine, seeded, params={"guide_height": "1.5", "pixel_size": 0.03})
    assert pt.project.apply(args=[ok]).get()["outcome"] == "succeeded"


def test_a_cloud_in_feet_is_projected_with_its_metre_settings_converted(embedded,
                                                                         tmp_path: Path) -> None:
    """Autzen (a real LAS in international feet): a 0.02 m pixel is 0.0656 ft, not 0.02 ft
    (a 6 mm pixel); the MCOP image stays in the cloud's feet."""
    import io
    import shutil

    import services.projector.tasks as pt
    from pirqa.mcop import load_mcop

    settings, engine = embedded
    cloud = tmp_path / "autzen.laz"
    shutil.copy(REAL / "autzen_trim.laz", cloud)
    length_ft = 100.0
    footprint = {"type": "FeatureCollection", "features": [{"type": "Feature", "properties": {},
                 "geometry": {"type": "LineString", "coordinates": [
                     [636400.0, 849200.0], [636400.0 + length_ft, 849200.0]]}}]}
    job_id = _job(engine, _seed(settings, engine, cloud, footprint),
                  params={"pixel_size": 0.05, "height_px": 64})
    result = pt.project.apply(args=[job_id]).get()
    assert result["outcome"] == "succeeded", _state(engine, job_id).error
    with Session(engine) as session:
        key = next(a.object_key for a in list_artifacts(session, job_id) if a.name == "mcop.npz")
    image = load_mcop(io.BytesIO(store_from_settings(settings).get_bytes(key)))
    assert image.pixel_size == pytest.approx(0.05 / 0.3048)
    # both faces of the wall's 100 ft (30.5 m): about 2 x 610 pixels of 5 cm, not 2 x 2,000
    # of 0.05 ft
    assert image.width == pytest.approx(2 * length_ft * 0.3048 / 0.05, rel=0.1)


def test_bad_input_fails_at_once_with_a_sentence(embedded, tmp_path: Path) -> None:
    import services.projector.tasks as pt

    settings, engine = embedded
    good = tmp_path / "good.ply"
    footprint = _write_wall(good)
    bad = tmp_path / "site.ply"
    bad.write_bytes(good.read_bytes()[:500])
    job_id = _job(engine, _seed(settings, engine, bad, footprint))
    assert pt.project.apply(args=[job_id]).get()["outcome"] == "failed"
    job = _state(engine, job_id)
    assert job.state == "failed" and job.attempts == 1
    assert job.error.startswith("site.ply: ") and str(tmp_path) not in job.error


def test_footprint_outside_the_cloud_fails_with_the_extents(embedded, tmp_path: Path) -> None:
    import services.projector.tasks as pt

    settings, engine = embedded
    footprint = _write_wall(tmp_path / "wall.ply")
    coords = footprint["features"][0]["geometry"]["coordinates"]
    footprint["features"][0]["geometry"]["coordinates"] = [[x + 500, y] for x, y in coords]
    job_id = _job(engine, _seed(settings, engine, tmp_path / "wall.ply", footprint))
    pt.project.apply(args=[job_id]).get()
    job = _state(engine, job_id)
    assert job.state == "failed" and "outside the cloud" in job.error and "CRS" in job.error


def test_duplicate_deliveries_do_nothing(embedded, tmp_path: Path) -> None:
    import services.projector.tasks as pt

    settings, engine = embedded
    seeded = _seed(settings, engine, tmp_path / "wall.ply", _write_wall(tmp_path / "wall.ply"))
    done = _job(engine, seeded)
    pt.project.apply(args=[done]).get()
    assert pt.project.apply(args=[done]).get()["outcome"] == "skipped"
    cancelled = _job(engine, seeded)
    with Session(engine) as session:
        cancel(session, cancelled)
    assert pt.project.apply(args=[cancelled]).get()["outcome"] == "skipped"
    assert _state(engine, cancelled).attempts == 0
    assert pt.project.apply(args=[new_id()]).get()["outcome"] == "missing"


_flaky_calls: list[int] = []


@q.job_task("pirqa.projection.unit-flaky-store")
def _flaky(ctx: q.JobContext) -> None:
    """Fails like an unreachable object store the first ``params.failures`` times."""
    _flaky_calls.append(ctx.job.attempts)
    with ctx.stage("store", until=1.0):
        if len(_flaky_calls) <= ctx.job.params["failures"]:
            raise urllib3.exceptions.MaxRetryError(None, "/bucket", "connection refused")


def test_transient_fault_is_retried_then_succeeds(embedded, tmp_path: Path) -> None:
    settings, engine = embedded
    seeded = _seed(settings, engine, tmp_path / "wall.ply", _write_wall(tmp_path / "wall.ply"))
    _flaky_calls.clear()
    _flaky.retry_backoff_base = 0.01
    job_id = _job(engine, seeded, params={"failures": 1})
    retries = _sample("pirqa_task_retries_total", {"kind": "project", "reason": "MaxRetryError"})
    _flaky.apply(args=[job_id])  # eager: the retry runs at once
    job = _state(engine, job_id)
    assert job.state == "succeeded" and job.attempts == 2 and _flaky_calls == [1, 2]
    assert _sample("pirqa_task_retries_total",
                   {"kind": "project", "reason": "MaxRetryError"}) == retries + 1


def test_transient_fault_every_time_fails_after_max_attempts(embedded, tmp_path: Path) -> None:
    settings, engine = embedded
    seeded = _seed(settings, engine, tmp_path / "wall.ply", _write_wall(tmp_path / "wall.ply"))
    _flaky_calls.clear()
    _flaky.retry_backoff_base = 0.01
    job_id = _job(engine, seeded, params={"failures": 99}, max_attempts=3)
    _flaky.apply(args=[job_id])
    job = _state(engine, job_id)
    assert job.state == "failed" and job.attempts == 3 and len(_flaky_calls) == 3
    assert "could not be reached on each of the job's 3 attempts" in job.error


def test_retry_is_not_mistaken_for_a_lost_message(embedded, tmp_path: Path) -> None:
    """The back-off delay counts as 'enqueued in the future': the reconciler waits for it."""
    from pirqa.jobs import list_stale

    settings, engine = embedded
    seeded = _seed(settings, engine, tmp_path / "wall.ply", _write_wall(tmp_path / "wall.ply"))
    job_id = _job(engine, seeded)
    with Session(engine) as session:
        mark_enqueued(session, job_id, task_id="t", now=utcnow() + timedelta(seconds=120))
        assert job_id not in [j.id for j in list_stale(session, lost_after_s=30)]


# --------------------------------------------------------------------------- the reconciler


def _age(engine, job_id: str, **columns_seconds_ago: float) -> None:
    now = utcnow()
    values = {k: now - timedelta(seconds=v) for k, v in columns_seconds_ago.items()}
    with Session(engine) as session:
        session.execute(update(Job).where(Job.id == job_id).values(**values))
        session.commit()


def test_reconciler_resends_a_lost_message_and_leaves_waiting_ones(embedded,
                                                                   tmp_path: Path) -> None:
    settings, engine = embedded
    seeded = _seed(settings, engine, tmp_path / "wall.ply", _write_wall(tmp_path / "wall.ply"))
    waiting, lost = _job(engine, seeded), _job(engine, seeded)
    with Session(engine) as session:
        for job_id in (waiting, lost):
            mark_enqueued(session, job_id, task_id=q.enqueue_job(job_id, "project"))
    assert q.queue_depths(settings)["projection"] == 2
    # lose one message: delete its file from the embedded broker's queue folder
    lost_task = _state(engine, lost).task_id
    from pirqa.queue.broker import _fs_messages

    for path in _fs_messages(settings, "projection"):
        if lost_task in path.read_text():
            path.unlink()
    assert q.waiting_task_ids(settings) == {_state(engine, waiting).task_id}
    _age(engine, waiting, enqueued_at=60)
    _age(engine, lost, enqueued_at=60)
    with Session(engine) as session:
        report = q.reconcile_jobs(session, settings)
    assert report.requeued == [lost] and report.waiting == [waiting]
    assert _state(engine, lost).task_id != lost_task
    assert _state(engine, lost).task_id in q.waiting_task_ids(settings)
    assert q.queue_depths(settings)["projection"] == 2


def test_reconciler_requeues_dead_workers_jobs_and_fails_exhausted_ones(embedded,
                                                                        tmp_path: Path) -> None:
    from pirqa.jobs import start_attempt

    settings, engine = embedded
    seeded = _seed(settings, engine, tmp_path / "wall.ply", _write_wall(tmp_path / "wall.ply"))
    alive, dead, exhausted = (_job(engine, seeded, max_attempts=2) for _ in range(3))
    with Session(engine) as session:
        for job_id in (alive, dead, exhausted):
            start_attempt(session, job_id, task_id="worker-task")
        session.execute(update(Job).where(Job.id == exhausted).values(attempts=2))
        session.commit()
    _age(engine, dead, heartbeat_at=120)
    _age(engine, exhausted, heartbeat_at=120)
    sent: list[tuple[str, str]] = []
    with Session(engine) as session:
        report = q.reconcile_jobs(session, settings, waiting=set(),
                                  send=lambda job_id, kind, tid: sent.append((job_id, kind))
                                  or True)
    assert report.requeued == [dead] and report.failed == [exhausted]
    assert sent == [(dead, "project")]
    assert _state(engine, alive).state == "running"
    assert _state(engine, dead).state == "queued"
    job = _state(engine, exhausted)
    assert job.state == "failed" and "stopped answering" in job.error


def test_reconciler_fails_a_kind_without_a_worker(embedded, tmp_path: Path,
                                                  monkeypatch) -> None:
    settings, engine = embedded
    monkeypatch.delitem(q.JOB_TASKS, "train", raising=False)  # an installation without it
    seeded = _seed(settings, engine, tmp_path / "wall.ply", _write_wall(tmp_path / "wall.ply"))
    with Session(engine) as session:
        job_id = create_job(session, kind="train", team_id=seeded["team_id"]).id
    _age(engine, job_id, created_at=60)
    with Session(engine) as session:
        report = q.reconcile_jobs(session, settings, waiting=set())
    assert report.failed == [job_id]
    assert "cannot run on this installation yet" in _state(engine, job_id).error


def test_enqueue_survives_an_unreachable_broker(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.delitem(q.JOB_TASKS, "complete", raising=False)  # no inference worker yet
    s = Settings.from_env({}, data_dir=tmp_path, broker_url="redis://127.0.0.1:1/0")
    q.configure(s)
    try:
        t0 = time.monotonic()
        task_id = q.enqueue_job(new_id(), "project")
        assert len(task_id) == 36
        assert time.monotonic() - t0 < 5  # a submit must not hang while Redis is down
        with pytest.raises(PirqaInputError, match="cannot run on this installation"):
            q.enqueue_job(new_id(), "complete")
    finally:
        q.configure(Settings.from_env({}, data_dir=tmp_path / "other"))


def test_metric_labels_never_carry_ids() -> None:
    for metric in (metrics.JOBS_FINISHED, metrics.JOB_DURATION, metrics.STAGE_DURATION,
                   metrics.HTTP_REQUESTS, metrics.POINTS_PROCESSED, metrics.BYTES_MOVED):
        assert not {"job_id", "team_id", "job", "team", "path"} & set(metric._labelnames)


@q.job_task("pirqa.projection.unit-slow")
def _over_time(ctx: q.JobContext) -> None:
    """Stands in for a job that runs past its soft limit (Celery raises this in the task)."""
    from celery.exceptions import SoftTimeLimitExceeded

    with ctx.stage("project", until=0.5):
        raise SoftTimeLimitExceeded()


def test_soft_time_limit_fails_the_job_with_advice(embedded, tmp_path: Path) -> None:
    settings, engine = embedded
    seeded = _seed(settings, engine, tmp_path / "wall.ply", _write_wall(tmp_path / "wall.ply"))
    job_id = _job(engine, seeded)
    assert _over_time.apply(args=[job_id]).get()["outcome"] == "failed"
    job = _state(engine, job_id)
    assert job.state == "failed" and job.attempts == 1
    assert f"time limit of {settings.task_soft_time_limit_s} s" in job.error
    assert "PIRQA_TASK_SOFT_TIME_LIMIT_S" in job.error


@q.job_task("pirqa.projection.unit-cancelled")
def _cancelled_meanwhile(ctx: q.JobContext) -> None:
    """Cancels its own job between two stages, as a user would through the API."""
    with ctx.stage("read", until=0.3):
        with Session(make_engine(ctx.settings.database_url)) as session:
            cancel(session, ctx.job.id)
    with ctx.stage("project", until=0.9):
        raise AssertionError("the stage after a cancel must not run")


def test_a_cancelled_job_stops_at_the_next_stage(embedded, tmp_path: Path) -> None:
    settings, engine = embedded
    seeded = _seed(settings, engine, tmp_path / "wall.ply", _write_wall(tmp_path / "wall.ply"))
    job_id = _job(engine, seeded)
    assert _cancelled_meanwhile.apply(args=[job_id]).get()["outcome"] == "cancelled"
    job = _state(engine, job_id)
    assert job.state == "cancelled" and job.error is None


@q.job_task("pirqa.projection.unit-bug")
def _buggy(ctx: q.JobContext) -> None:
    """A programming error inside a task."""
    raise ZeroDivisionError("division by zero")


def test_a_bug_fails_the_job_without_blaming_the_input(embedded, tmp_path: Path) -> None:
    settings, engine = embedded
    seeded = _seed(settings, engine, tmp_path / "wall.ply", _write_wall(tmp_path / "wall.ply"))
    job_id = _job(engine, seeded)
    result = _buggy.apply(args=[job_id])
    assert isinstance(result.result, ZeroDivisionError)  # raised, so Celery logs it
    job = _state(engine, job_id)
    assert job.state == "failed" and job.attempts == 1
    assert "internal error (ZeroDivisionError)" in job.error and job_id in job.error


@pytest.mark.parametrize(("argv", "message"), [
    (["worker", "--queues", "projection,rendering"], "unknown queue(s) rendering"),
    (["worker", "--queues", "inference", "--concurrency", "2"], "one task per GPU"),
    (["worker", "--queues", "projection", "--concurrency", "0"], "must be at least 1"),
])
def test_worker_command_refuses_bad_arguments(argv: list[str], message: str,
                                              capsys: pytest.CaptureFixture) -> None:
    from pirqa.cli import main

    assert main(argv) == 2
    assert message in capsys.readouterr().err


def test_worker_command_line_names_the_queues_and_limits() -> None:
    argv = q.worker_argv(["inference"], app="services.inferencer.worker", concurrency=1,
                         hostname="inference@gpu0", metrics_port=9101)
    assert argv[1:6] == ["-m", "celery", "-A", "services.inferencer.worker", "worker"]
    assert argv[argv.index("-Q") + 1] == "inference"
    assert argv[argv.index("--concurrency") + 1] == "1"
    assert argv[argv.index("--metrics-port") + 1] == "9101"
    beat = q.worker_argv([q.MAINTENANCE_QUEUE], app="services.trainer.worker", beat=True,
                         schedule="/x/beat-schedule")
    assert "--beat" in beat and beat[beat.index("--schedule") + 1] == "/x/beat-schedule"


def test_a_worker_of_several_queues_includes_each_queues_entry_point() -> None:
    from pirqa.commands.worker import worker_apps

    app, include = worker_apps(["projection", "inference", "training"])
    assert app == "services.projector.worker"
    assert include == ("services.inferencer.worker", "services.trainer.worker")
    argv = q.worker_argv(["projection", "inference"], app=app, include=include[:1])
    assert argv[argv.index("--include") + 1] == "services.inferencer.worker"


def test_reconfiguring_moves_sending_to_the_new_broker(tmp_path: Path) -> None:
    first = Settings.from_env({}, data_dir=tmp_path / "a")
    second = Settings.from_env({}, data_dir=tmp_path / "b")
    q.configure(first)
    q.enqueue_job(new_id(), "project")
    q.configure(second)
    q.enqueue_job(new_id(), "project")
    q.enqueue_job(new_id(), "project")
    assert q.queue_depths(first)["projection"] == 1
    assert q.queue_depths(second)["projection"] == 2
    assert "file://" in q.app.conf.result_backend and str(tmp_path / "b") in str(
        q.app.backend.path)


def test_reconfiguring_back_and_forth_never_reuses_a_closed_pool(tmp_path: Path) -> None:
    first = Settings.from_env({}, data_dir=tmp_path / "a")
    second = Settings.from_env({}, data_dir=tmp_path / "b")
    for settings in (first, second, first, first.replace(train_steps=7), second, first):
        q.configure(settings)
        q.enqueue_job(new_id(), "project")  # a closed pool raises "Acquire on closed pool"
    assert q.queue_depths(first)["projection"] == 4
    assert q.queue_depths(second)["projection"] == 2
    # settings that differ outside the broker keep the broker's connections
    q.configure(first)
    pool = q.app.pool
    q.configure(first.replace(train_steps=9))
    assert q.app.pool is pool


def test_database_down_at_start_retries_the_message_with_backoff(tmp_path: Path,
                                                                 monkeypatch) -> None:
    import services.projector.tasks as pt

    # a PostgreSQL URL where nothing listens: every connection attempt is refused
    settings = Settings.from_env({}, data_dir=tmp_path, database_url="postgresql://"
                                 "postgres@127.0.0.1:1/none")
    q.configure(settings)
    monkeypatch.setattr(pt.project, "max_retries", 2)
    monkeypatch.setattr(pt.project, "retry_backoff_base", 0.01)
    labels = {"kind": "project", "reason": "OperationalError"}
    before = _sample("pirqa_task_retries_total", labels)
    try:
        result = pt.project.apply(args=[new_id()])  # eager: each retry runs at once
        assert isinstance(result.result, sa_exc.OperationalError)
        assert _sample("pirqa_task_retries_total", labels) == before + 3  # 2 retries + the last
    finally:
        q.configure(Settings.from_env({}, data_dir=tmp_path / "other"))
