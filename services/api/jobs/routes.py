from __future__ import annotations

from typing import Annotated, Literal

from fastapi import APIRouter, BackgroundTasks, Header, Query, Response

from pirqa.db import Job
from pirqa.params import JobKind
from services.api.audit import service as audit
from services.api.deps import CurrentKey, SessionDep, SettingsDep, WriterKey, require_writer
from services.api.errors import COMMON_ERRORS, error_responses, not_found
from services.api.jobs import service
from services.api.jobs.schemas import JobCreate, JobPublic, SiteJobsCreate
from services.api.pagination import LINK_HEADER, Page, PagingDep
from services.api.sites import service as sites

router = APIRouter(tags=["jobs"], responses=error_responses(*COMMON_ERRORS, 403, 404))


def _get(session, key, job_id: str) -> Job:
    job = service.get(session, team_id=key.team_id, job_id=job_id)
    if job is None:
        raise not_found("job", job_id)
    return job


@router.post("/v1/jobs", response_model=JobPublic, status_code=202,
             responses={200: {"description": "the job submitted earlier with this "
                                             "Idempotency-Key", "model": JobPublic},
                        **error_responses(409, 422, 429)})
def submit_job(body: JobCreate, key: WriterKey, session: SessionDep, settings: SettingsDep,
               response: Response, background: BackgroundTasks,
               idempotency_key: Annotated[str | None, Header(alias="Idempotency-Key")] = None,
               ) -> Job:
    """Submit a job; repeating the request with the same Idempotency-Key returns the same job.

    429 with Retry-After when the team has as many queued jobs as its quota allows.
    """
    def audited(job: Job) -> None:
        audit.record(session, key=key, action="job.submit", target_type="job", target_id=job.id,
                     details={"kind": job.kind, "structure_id": job.structure_id,
                              "upload_id": job.upload_id}, commit=False)

    job, created = service.submit(session, team_id=key.team_id, request=body,
                                  idempotency_key=idempotency_key,
                                  max_attempts=settings.job_max_attempts,
                                  retry_after_s=settings.quota_retry_after_s,
                                  shared_teams=settings.train_shared_teams,
                                  on_create=audited, send_later=background.add_task)
    response.status_code = 202 if created else 200
    response.headers["Location"] = f"/v1/jobs/{job.id}"
    return job


@router.post("/v1/sites/{site_id}/jobs", response_model=Page[JobPublic], status_code=202,
             responses={200: {"description": "the jobs submitted earlier with this "
                                             "Idempotency-Key", "model": Page[JobPublic]},
                        **error_responses(409, 413, 422, 429)})
def submit_site_jobs(site_id: str, body: SiteJobsCreate, key: CurrentKey, session: SessionDep,
                     settings: SettingsDep, response: Response, background: BackgroundTasks,
                     idempotency_key: Annotated[str | None, Header(alias="Idempotency-Key")]
                     = None) -> dict:
    """Submit one project or complete job per listed structure of the site (every structure
    without ``structure_ids``), all with the same params, on the site's survey.

    All or nothing: a structure of another team (404), of another site or off the survey
    (422) submits none. The answer lists the jobs, in the order of ``structure_ids``;
    repeating the request with the same Idempotency-Key returns the same jobs (200)."""
    site = sites.get(session, team_id=key.team_id, site_id=site_id)
    if site is None:
        raise not_found("site", site_id)
    require_writer(key)

    def audited(job: Job) -> None:
        audit.record(session, key=key, action="job.submit", target_type="job", target_id=job.id,
                     details={"kind": job.kind, "structure_id": job.structure_id,
                              "upload_id": job.upload_id, "site_id": site_id}, commit=False)

    made, created = service.submit_for_site(session, site=site, request=body,
                                            max_attempts=settings.job_max_attempts,
                                            retry_after_s=settings.quota_retry_after_s,
                                            idempotency_key=idempotency_key,
                                            on_create=audited, send_later=background.add_task)
    response.status_code = 202 if created else 200
    return {"items": made, "total": len(made), "next": None}


@router.get("/v1/jobs", response_model=Page[JobPublic], responses=LINK_HEADER)
def list_jobs(key: CurrentKey, session: SessionDep, paging: PagingDep,
              state: Literal["queued", "running", "succeeded", "failed", "cancelled"]
              | None = None,
              kind: JobKind | None = None,
              structure_id: Annotated[str | None, Query(max_length=36)] = None,
              upload_id: Annotated[str | None, Query(max_length=36)] = None) -> dict:
    """List the team's jobs, newest first (of one structure with ``structure_id``, of one
    upload with ``upload_id``: ``kind=index&upload_id=...`` is an upload's index job)."""
    return paging.rows(session, service.jobs_query(team_id=key.team_id, state=state, kind=kind,
                                                   structure_id=structure_id,
                                                   upload_id=upload_id))


@router.get("/v1/jobs/{job_id}", response_model=JobPublic)
def read_job(job_id: str, key: CurrentKey, session: SessionDep) -> Job:
    """Return a job's state, stage, progress and error."""
    return _get(session, key, job_id)


@router.post("/v1/jobs/{job_id}/cancel", response_model=JobPublic,
             responses=error_responses(409))
def cancel_job(job_id: str, key: CurrentKey, session: SessionDep) -> Job:
    """Cancel a queued or running job (a running one stops at its next progress report)."""
    job = _get(session, key, job_id)
    require_writer(key)
    was = job.state
    job = service.cancel(session, job=job)
    if was != job.state:
        audit.record(session, key=key, action="job.cancel", target_type="job", target_id=job.id,
                     details={"was": was})
    return job


@router.post("/v1/jobs/{job_id}/retry", response_model=JobPublic, status_code=202,
             responses=error_responses(409, 413))
def retry_job(job_id: str, key: CurrentKey, session: SessionDep,
              settings: SettingsDep) -> Job:
    """Queue a failed or cancelled job again, with its attempts reset.

    429 with Retry-After when the team has as many queued jobs as its quota allows, 413 when
    it has no storage left for the job's outputs."""
    job = _get(session, key, job_id)
    require_writer(key)
    was = job.state
    job = service.retry(session, job=job, retry_after_s=settings.quota_retry_after_s)
    audit.record(session, key=key, action="job.retry", target_type="job", target_id=job.id,
                 details={"was": was})
    return job
