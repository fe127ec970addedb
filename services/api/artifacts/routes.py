from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import RedirectResponse

from pirqa.db import Artifact
from services.api.artifacts import service
from services.api.artifacts.schemas import ArtifactPublic
from services.api.deps import CurrentKey, SessionDep, SettingsDep, StoreDep
from services.api.errors import COMMON_ERRORS, error_responses, not_found
from services.api.jobs import service as jobs
from services.api.pagination import LINK_HEADER, Page, PagingDep
from services.api.uploads.routes import absolute

router = APIRouter(tags=["artifacts"], responses=error_responses(*COMMON_ERRORS, 404))


def _public(request: Request, art: Artifact, store, ttl_s: int) -> ArtifactPublic:
    url, expires_at = service.download_url(artifact=art, store=store, ttl_s=ttl_s)
    return ArtifactPublic(name=art.name, content_type=art.content_type,
                          size_bytes=art.size_bytes, sha256=art.sha256,
                          url=absolute(request, url), expires_at=expires_at,
                          created_at=art.created_at)


@router.get("/v1/jobs/{job_id}/artifacts", response_model=Page[ArtifactPublic],
            responses=LINK_HEADER)
def list_artifacts(job_id: str, request: Request, key: CurrentKey, session: SessionDep,
                   store: StoreDep, settings: SettingsDep, paging: PagingDep) -> dict:
    """List a job's artifacts by name, with short-lived download URLs."""
    job = jobs.get(session, team_id=key.team_id, job_id=job_id)
    if job is None:
        raise not_found("job", job_id)
    return paging.rows(session, service.artifacts_query(job=job),
                       lambda a: _public(request, a, store, settings.presign_ttl_s))


@router.get("/v1/jobs/{job_id}/artifacts/{name}", status_code=307,
            response_class=RedirectResponse,
            responses={307: {"description": "redirect to a presigned download URL"}})
def download_artifact(job_id: str, name: str, request: Request, key: CurrentKey,
                      session: SessionDep, store: StoreDep,
                      settings: SettingsDep) -> RedirectResponse:
    """Redirect to a short-lived download URL of one artifact."""
    job = jobs.get(session, team_id=key.team_id, job_id=job_id)
    if job is None:
        raise not_found("job", job_id)
    art = service.get(session, job=job, name=name)
    if art is None:
        raise not_found("artifact", name)
    url, _ = service.download_url(artifact=art, store=store, ttl_s=settings.presign_ttl_s)
    return RedirectResponse(absolute(request, url), status_code=307)
