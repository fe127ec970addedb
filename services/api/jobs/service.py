from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from sqlalchemy import Select, String, bindparam, literal, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from pirqa import jobs, versions
from pirqa.db import Job, Site, Structure, Team, Upload
from pirqa.errors import PirqaInputError
from pirqa.params import stored_params
from pirqa.queue import send
from services.api.errors import Conflict, Invalid, NotFound, not_found
from services.api.jobs.schemas import MAX_SITE_JOBS, JobCreate, SiteJobsCreate
from services.api.models import service as models
from services.api.quotas import check_jobs, check_room_for_outputs
from services.api.uploads.service import PREVIEW_READY, check_footprint_on, check_footprint_within

log = logging.getLogger("pirqa.api.jobs")


@dataclass(frozen=True)
class _Request:
    """A submission, whatever its kind: the row's columns and the params the client set."""

    kind: str
    structure_id: str | None
    upload_id: str | None
    model_version_id: str | None
    params: dict
    site_id: str | None = None  # an index job's site: the upload becomes its survey

    @classmethod
    def of(cls, body: JobCreate) -> _Request:
        return cls(kind=body.kind, structure_id=getattr(body, "structure_id", None),
                   upload_id=getattr(body, "upload_id", None),
                   model_version_id=getattr(body, "model_version_id", None),
                   params=stored_params(body.params), site_id=getattr(body, "site_id", None))


def get(session: Session, *, team_id: str, job_id: str) -> Job | None:
    return jobs.get_job(session, job_id, team_id=team_id)


def jobs_query(*, team_id: str, state: str | None, kind: str | None,
               structure_id: str | None = None, upload_id: str | None = None) -> Select:
    """The team's jobs, newest first."""
    stmt = select(Job).where(Job.team_id == team_id)
    if structure_id:
        stmt = stmt.where(Job.structure_id == structure_id)
    if upload_id:
        stmt = stmt.where(Job.upload_id == upload_id)
    if state:
        stmt = stmt.where(Job.state == state)
    if kind:
        stmt = stmt.where(Job.kind == kind)
    return stmt.order_by(Job.created_at.desc(), Job.id)


@dataclass(frozen=True)
class _Preflight:
    """What a submission must know before it writes, read in one round trip."""

    existing_id: str | None  # the team's job with this Idempotency-Key
    structure_found: bool
    upload_state: str | None  # None: no such upload of the team
    quota_queued_jobs: int | None
    quota_storage_bytes: int | None
    footprint: dict | None = None  # the structure's, when the job names an upload too
    cloud_bounds: Any = None  # the upload's preview bounds, once its preview is ready
    upload_filename: str | None = None


_PREFLIGHTS: dict[tuple[bool, bool, bool], Any] = {}


def _preflight_statement(*, by_key: bool, structure: bool, upload: bool) -> Any:
    """The preflight's SELECT for one shape of request, built once: its parameters are bound
    at execution (building the expression and its cache key on every submission cost about
    as much CPU as the rest of the request's SQL)."""
    shape = (by_key, structure, upload)
    stmt = _PREFLIGHTS.get(shape)
    if stmt is not None:
        return stmt

    def sub(stmt):
        return stmt.limit(1).scalar_subquery()

    none = literal(None)
    team_id, key = bindparam("team_id", type_=String), bindparam("key", type_=String)
    sid, uid = bindparam("structure_id", type_=String), bindparam("upload_id", type_=String)
    stmt = select(
        sub(select(Job.id).where(Job.team_id == team_id, Job.idempotency_key == key))
        if by_key else none,
        sub(select(Structure.id).where(Structure.id == sid, Structure.team_id == team_id))
        if structure else none,
        sub(select(Upload.state).where(Upload.id == uid, Upload.team_id == team_id))
        if upload else none,
        sub(select(Team.quota_queued_jobs).where(Team.id == team_id)),
        sub(select(Team.quota_storage_bytes).where(Team.id == team_id)),
        # what the footprint-on-the-cloud check needs, in the same round trip
        *((sub(select(Structure.footprint).where(Structure.id == sid,
                                                 Structure.team_id == team_id)),
           sub(select(Upload.preview).where(Upload.id == uid, Upload.team_id == team_id,
                                            Upload.preview_state == PREVIEW_READY)),
           sub(select(Upload.filename).where(Upload.id == uid, Upload.team_id == team_id)))
          if structure and upload else (none, none, none)),
    )
    return _PREFLIGHTS.setdefault(shape, stmt)


def _preflight(session: Session, *, team_id: str, body: _Request,
               idempotency_key: str | None) -> _Preflight:
    stmt = _preflight_statement(by_key=idempotency_key is not None,
                                structure=body.structure_id is not None,
                                upload=body.upload_id is not None)
    row = session.execute(stmt, {"team_id": team_id, "key": idempotency_key,
                                 "structure_id": body.structure_id,
                                 "upload_id": body.upload_id}).one()
    preview = row[6] if isinstance(row[6], dict) else {}
    return _Preflight(existing_id=row[0], structure_found=row[1] is not None,
                      upload_state=row[2], quota_queued_jobs=row[3],
                      quota_storage_bytes=row[4], footprint=row[5],
                      cloud_bounds=preview.get("cloud_bounds"), upload_filename=row[7])


def _check_inputs(session: Session, *, team_id: str, body: _Request, pre: _Preflight) -> None:
    if body.structure_id is not None and not pre.structure_found:
        raise not_found("structure", body.structure_id)
    if body.upload_id is not None:
        if pre.upload_state is None:
            raise not_found("upload", body.upload_id)
        if pre.upload_state != "committed":
            raise Conflict(f"upload {body.upload_id} is {pre.upload_state}, not committed; "
                           "send its parts and commit it before submitting a job")
    if pre.footprint is not None and pre.cloud_bounds:
        # a footprint off the cloud would fail in the worker: say so at the door
        check_footprint_within(pre.footprint, pre.cloud_bounds,
                               filename=pre.upload_filename or "")
    if body.model_version_id is not None and models.get(
            session, team_id=team_id, model_id=body.model_version_id) is None:
        raise not_found("model version", body.model_version_id)
    if body.kind == "train":
        _check_init_from(session, team_id=team_id, init_from=body.params.get("init_from"))
    if body.kind not in send.JOB_TASKS:
        raise Invalid(f"jobs of kind {body.kind!r} cannot run on this installation yet; "
                      f"available: {', '.join(sorted(send.JOB_TASKS))}")


def _check_init_from(session: Session, *, team_id: str, init_from: str | None) -> None:
    """A training that fine-tunes a named version: it must be one the team can use, with a
    checkpoint (refused here, not after the job has queued)."""
    if init_from in (None, "active", "shipped", "none"):
        return
    row = versions.visible(session, team_id=team_id, model_id=init_from)
    if row is None:
        raise Invalid(f"params.init_from: model version {init_from} does not exist or is not "
                      "this team's; use 'active', 'shipped', 'none' or one of GET /v1/models")
    if not row.checkpoint_key or row.state in (versions.TRAINING, versions.FAILED):
        raise Invalid(f"params.init_from: model version {init_from} is {row.state} and has no "
                      "usable checkpoint; fine-tune an evaluated version instead")


def _same_request(job: Job, body: _Request) -> bool:
    return (job.kind, job.structure_id, job.upload_id, job.model_version_id,
            job.params or {}) == (body.kind, body.structure_id, body.upload_id,
                                  body.model_version_id, body.params)


def _twin(job: Job, body: _Request, idempotency_key: str | None) -> tuple[Job, bool]:
    if not _same_request(job, body):
        raise Conflict(f"the Idempotency-Key {idempotency_key!r} was used for a different job "
                       f"({job.id}); use a new key for a new job")
    return job, False


def _clean_key(key: str, *, limit: int) -> str:
    """An Idempotency-Key header, stripped; 422 unless 1 to ``limit`` printable characters."""
    key = key.strip()
    if not 1 <= len(key) <= limit or not key.isprintable():
        raise Invalid(f"the Idempotency-Key header must be 1 to {limit} printable characters")
    return key


def _same_index(session: Session, job: Job, body: _Request, *, site: Site | None,
                retry_after_s: int) -> tuple[Job, bool]:
    """A second index job of an upload: the first one answers (a failed or cancelled one is
    run again), and the upload becomes ``site``'s survey once that job has succeeded (at
    once when it has already)."""
    if (job.params or {}) != body.params:
        raise Conflict(f"upload {body.upload_id} is indexed by job {job.id} with params "
                       f"{job.params or {}}; an upload has one index: submit without params "
                       "or with the same ones", code="index_exists")
    if site is not None:
        _wait_for_index(session, site=site, job_id=job.id)
    if job.state in ("failed", "cancelled"):
        return retry(session, job=job, retry_after_s=retry_after_s), True
    return job, False


def _wait_for_index(session: Session, *, site: Site, job_id: str) -> None:
    """Mark ``site`` as waiting for the index job ``job_id`` of an upload, or make that upload
    its survey if the job has succeeded already (committed). The job's row is locked first,
    so a worker marking it succeeded meanwhile either sees the mark or is seen to have
    succeeded (:func:`pirqa.jobs.succeed` promotes in its own transaction)."""
    state, upload_id = session.execute(select(Job.state, Job.upload_id).where(
        Job.id == job_id).with_for_update()).one()
    if state == "succeeded":
        site.survey_upload_id, site.pending_survey_upload_id = upload_id, None
    else:
        site.pending_survey_upload_id = upload_id
    session.commit()


def submit(session: Session, *, team_id: str, request: JobCreate, idempotency_key: str | None,
           max_attempts: int, retry_after_s: int = 30,
           shared_teams: tuple[str, ...] | None = None,
           on_create: Callable[[Job], None] | None = None,
           send_later: Callable[..., None] | None = None) -> tuple[Job, bool]:
    """Create and enqueue a job; return (job, created). A repeated key returns its job.

    ``on_create(job)`` runs in the job's own transaction (the audit event commits with it).
    The row is written already marked as sent, with the message's task id, and the message
    goes out after the commit: if it is lost (broker down, process killed in between), the
    reconciler sends it again, as for any message lost after it was sent. With
    ``send_later(fn, *args, **kwargs)`` (a route's background tasks) it goes out after the
    answer, so the client does not wait for the broker.
    """
    body = _Request.of(request)
    if idempotency_key is not None:
        idempotency_key = _clean_key(idempotency_key, limit=255)
    site = None
    if body.kind == "index":  # one index per upload: the upload's own key, not the client's
        idempotency_key = jobs.index_key(str(body.upload_id))
        if body.site_id is not None:
            site = session.get(Site, body.site_id)
            if site is None or site.team_id != team_id:
                raise not_found("site", body.site_id)
    pre = _preflight(session, team_id=team_id, body=body, idempotency_key=idempotency_key)
    if pre.existing_id is not None:
        existing = jobs.get_job(session, pre.existing_id)
        if existing is not None:
            if body.kind == "index":  # only while its upload is still committed
                _check_inputs(session, team_id=team_id, body=body, pre=pre)
                return _same_index(session, existing, body, site=site,
                                   retry_after_s=retry_after_s)
            return _twin(existing, body, idempotency_key)
    _check_inputs(session, team_id=team_id, body=body, pre=pre)
    if body.kind == "train" and body.params.get("scope") == "shared" \
            and shared_teams is not None and team_id not in shared_teams:
        raise Invalid("params.scope: this team has not opted in to the institution's shared "
                      "model (PIRQA_TRAIN_SHARED_TEAMS); train with scope 'team'")
    if pre.quota_storage_bytes is not None:  # a job stores artifacts: it needs room
        check_room_for_outputs(session, team_id=team_id)
    if pre.quota_queued_jobs is not None:  # locks the team row, reads the quota again
        check_jobs(session, team_id=team_id, retry_after_s=retry_after_s)
    task_id = send.new_task_id()
    ours: list[str] = []

    def created(job: Job) -> None:
        ours.append(job.id)
        if site is not None:  # the survey once the job has succeeded (jobs.succeed)
            site.pending_survey_upload_id = job.upload_id
        if on_create is not None:
            on_create(job)

    job = jobs.create_job(session, team_id=team_id, kind=body.kind,
                          structure_id=body.structure_id, upload_id=body.upload_id,
                          params=body.params, idempotency_key=idempotency_key,
                          max_attempts=max_attempts, model_version_id=body.model_version_id,
                          check_existing=False, before_commit=created, task_id=task_id)
    if job.id not in ours:  # a concurrent request with the same key made it first
        if body.kind == "index":
            return _same_index(session, job, body, site=site, retry_after_s=retry_after_s)
        return _twin(job, body, idempotency_key)
    if send_later is not None:  # the kind was checked against the queue's tasks above
        send_later(send.send_job, job.id, job.kind, task_id=task_id)
    else:
        send.send_job(job.id, job.kind, task_id=task_id)
    return job, True


def enqueue(session: Session, *, job: Job) -> None:
    """Send the queued job to its worker queue (a broker fault leaves it to the reconciler)."""
    try:
        task_id = send.enqueue_job(job.id, job.kind)
    except PirqaInputError as exc:
        jobs.fail(session, job.id, error=exc.message)
        return
    jobs.mark_enqueued(session, job.id, task_id=task_id)


def cancel(session: Session, *, job: Job) -> Job:
    return jobs.cancel(session, job.id)


def retry(session: Session, *, job: Job, retry_after_s: int = 30) -> Job:
    """Queue a failed or cancelled job again; a retry is a submission for the quotas."""
    if job.state in ("failed", "cancelled"):  # others answer 409 in jobs.retry
        check_room_for_outputs(session, team_id=job.team_id)
        check_jobs(session, team_id=job.team_id, retry_after_s=retry_after_s)
    queued = jobs.retry(session, job.id)
    enqueue(session, job=queued)
    return jobs.get_job(session, job.id) or queued


# ---------------------------------------------------------------------------------------------
# one job per structure of a site: POST /v1/sites/{id}/jobs


def _site_structures(session: Session, *, site: Site, ids: list[str] | None) -> list[Structure]:
    """The structures a site submission names (all of the site's without ``ids``), checked:
    another team's is a 404 (as if it did not exist), another site's a 422."""
    if ids is None:
        rows = list(session.scalars(select(Structure).where(Structure.site_id == site.id)
                                    .order_by(Structure.created_at, Structure.id)))
        if not rows:
            raise Invalid(f"site {site.id} has no structures yet; add them with POST "
                          f"/v1/sites/{site.id}/structures", code="no_structures")
        if len(rows) > MAX_SITE_JOBS:
            raise Invalid(f"site {site.id} has {len(rows)} structures, more than the "
                          f"{MAX_SITE_JOBS} one request may submit; list them in "
                          "structure_ids, in batches")
        return rows
    twice = sorted({i for i in ids if ids.count(i) > 1})
    if twice:
        raise Invalid(f"structure_ids: {', '.join(twice)} listed more than once; list each "
                      "structure once")
    found = {s.id: s for s in session.scalars(select(Structure).where(
        Structure.id.in_(ids), Structure.team_id == site.team_id))}
    missing = [i for i in ids if i not in found]
    if missing:
        raise NotFound(f"structure {missing[0]} does not exist"
                       + (f" (nor {len(missing) - 1} more of structure_ids)"
                          if len(missing) > 1 else "")
                       + "; nothing was submitted")
    elsewhere = [found[i] for i in ids if found[i].site_id != site.id]
    if elsewhere:
        s = elsewhere[0]
        raise Invalid(f"structure {s.id} ({s.name!r}) belongs to site {s.site_id}, not to site "
                      f"{site.id}; submit it with its own site. Nothing was submitted",
                      code="structure_of_another_site")
    return [found[i] for i in ids]


def _check_on_survey(session: Session, *, upload: Upload, rows: list[Structure]) -> None:
    """422 ``footprint_outside_cloud`` naming the first structure off the survey: the index's
    bounds when the upload is indexed, else its preview's."""
    from pirqa.cloud import outside_survey
    from pirqa.mcop.footprint import footprint_bounds, parse_footprint

    found = jobs.survey_index(session, upload_id=upload.id)
    bounds = (found[0].result or {}).get("bounds") if found and found[0].state == "succeeded" \
        else None
    for row in rows:
        try:
            if bounds is not None:
                why = outside_survey(footprint_bounds(
                    parse_footprint(row.footprint, source="footprint"), 0.0), bounds)
                if why:
                    raise Invalid(f"its footprint {why}", code="footprint_outside_cloud")
            check_footprint_on(upload, row.footprint)
        except Invalid as exc:
            raise Invalid(f"structure {row.id} ({row.name!r}): {exc.message.rstrip('.')}. "
                          "Nothing was submitted", code=exc.code) from None


def _check_survey_indexed(session: Session, *, site: Site, upload_id: str) -> None:
    """409 unless the site's survey has been indexed: its structure jobs share the index."""
    found = jobs.survey_index(session, upload_id=upload_id)
    if found is None or found[0].state == "succeeded":
        return
    job = found[0]
    if job.state in ("queued", "running"):
        raise Conflict(f"the survey of site {site.id} (upload {upload_id}) is being indexed by "
                       f"job {job.id} ({job.state}, {job.progress:.0%}); submit once it has "
                       "succeeded", code="survey_not_indexed")
    raise Conflict(f"the survey of site {site.id} (upload {upload_id}) could not be indexed: "
                   f"job {job.id} {job.state}" + (f": {job.error.rstrip('.')}" if job.error else "")
                   + "; submit its index again to retry it, index another upload for the site, "
                   "or give upload_id to read this one whole", code="survey_not_indexed")


def _site_twins(session: Session, *, site: Site, request: SiteJobsCreate,
                idempotency_key: str) -> tuple[list[str], list[Job] | None]:
    """The jobs' keys and, when this very request made them before, those jobs; 409 when
    the key was used for another request.

    Each job's key is the header's, a digest of the request (kind, upload, params, model
    and the structures) and its structure, so a reuse of the header for anything else
    (another list, a subset, other params) is told apart from a repeat."""
    import hashlib
    import json

    ids = request.structure_ids or list(session.scalars(
        select(Structure.id).where(Structure.site_id == site.id)
        .order_by(Structure.created_at, Structure.id)))
    what = [request.kind, request.upload_id or site.survey_upload_id,
            getattr(request, "model_version_id", None), stored_params(request.params), ids]
    digest = hashlib.sha256(json.dumps(what, sort_keys=True).encode()).hexdigest()[:12]
    keys = [f"{idempotency_key}:{digest}:{i}" for i in ids]
    found = {j.idempotency_key: j for j in session.scalars(select(Job).where(
        Job.team_id == site.team_id,
        Job.idempotency_key.startswith(f"{idempotency_key}:", autoescape=True)))}
    if not found:
        return keys, None
    if set(found) != set(keys):
        raise Conflict(f"the Idempotency-Key {idempotency_key!r} was used for other jobs "
                       "(other structures, kind, upload or params); use a new key for new "
                       "jobs")
    return keys, [found[k] for k in keys]


def submit_for_site(session: Session, *, site: Site, request: SiteJobsCreate,
                    max_attempts: int, retry_after_s: int = 30,
                    idempotency_key: str | None = None,
                    on_create: Callable[[Job], None] | None = None,
                    send_later: Callable[..., None] | None = None) -> tuple[list[Job], bool]:
    """Create one job per structure (all or none: every input is checked first, the rows
    commit in one transaction), then send their messages (after the answer with
    ``send_later``); return (jobs, created). With ``idempotency_key``, each job is keyed by
    it and its structure, and repeating the request returns the same jobs."""
    team_id = site.team_id
    keys: list[str] | None = None
    if idempotency_key is not None:
        idempotency_key = _clean_key(idempotency_key, limit=200)  # + digest + structure
        keys, twins = _site_twins(session, site=site, request=request,
                                  idempotency_key=idempotency_key)
        if twins is not None:
            return twins, False
    upload_id = request.upload_id or site.survey_upload_id
    pending = site.pending_survey_upload_id
    if upload_id is None and pending is not None \
            and jobs.survey_index(session, upload_id=pending) is not None:
        # no survey yet, one being indexed (or whose index failed): 409 saying which
        _check_survey_indexed(session, site=site, upload_id=pending)
        upload_id = pending  # its index has succeeded (jobs.succeed promotes it: a race)
    if upload_id is None:
        raise Invalid(f"site {site.id} has no survey yet: index its upload first (POST /v1/jobs "
                      f'{{"kind": "index", "site_id": "{site.id}", "upload_id": ...}}) or give '
                      "upload_id", code="no_survey")
    upload = session.get(Upload, upload_id)
    if upload is None or upload.team_id != team_id:
        raise not_found("upload", upload_id)
    if upload.state != "committed":
        raise Conflict(f"upload {upload_id} is {upload.state}, not committed; send its parts "
                       "and commit it before submitting jobs")
    if request.upload_id is None:
        _check_survey_indexed(session, site=site, upload_id=upload_id)
    rows = _site_structures(session, site=site, ids=request.structure_ids)
    model_version_id = getattr(request, "model_version_id", None)
    if model_version_id is not None and models.get(
            session, team_id=team_id, model_id=model_version_id) is None:
        raise not_found("model version", model_version_id)
    if request.kind not in send.JOB_TASKS:
        raise Invalid(f"jobs of kind {request.kind!r} cannot run on this installation yet")
    _check_on_survey(session, upload=upload, rows=rows)
    check_room_for_outputs(session, team_id=team_id)
    check_jobs(session, team_id=team_id, retry_after_s=retry_after_s, adding=len(rows))
    params = stored_params(request.params)
    if keys is not None and len(keys) != len(rows):  # a structure came or went meanwhile
        raise Conflict("the site's structures changed while the jobs were submitted; "
                       "submit again")
    made = [jobs.new_job(team_id=team_id, kind=request.kind, structure_id=row.id,
                         upload_id=upload_id, params=params, max_attempts=max_attempts,
                         model_version_id=model_version_id, task_id=send.new_task_id(),
                         idempotency_key=keys[i] if keys is not None else None)
            for i, row in enumerate(rows)]
    session.add_all(made)
    try:
        session.flush()
        for job in made:
            if on_create is not None:
                on_create(job)
        session.commit()
    except IntegrityError:
        # a concurrent request with the same key made them first: answer its jobs
        session.rollback()
        if idempotency_key is None:
            raise
        _keys, twins = _site_twins(session, site=site, request=request,
                                   idempotency_key=idempotency_key)
        if twins is None:
            raise
        return twins, False
    for job in made:
        if send_later is not None:
            send_later(send.send_job, job.id, job.kind, task_id=job.task_id)
        else:
            send.send_job(job.id, job.kind, task_id=job.task_id)
    return made, True
