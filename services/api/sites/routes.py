from __future__ import annotations

from fastapi import APIRouter, Response

from services.api.audit import service as audit
from services.api.deps import CurrentKey, SessionDep, StoreDep, WriterKey, require_writer
from services.api.errors import COMMON_ERRORS, error_responses, not_found
from services.api.pagination import LINK_HEADER, Page, PagingDep
from services.api.sites import service
from services.api.sites.schemas import SiteCreate, SitePublic, SiteUpdate

router = APIRouter(tags=["sites"], responses=error_responses(*COMMON_ERRORS, 403, 404))

def present(site) -> SitePublic:
    return SitePublic.model_validate(site)


@router.post("/v1/sites", response_model=SitePublic, status_code=201,
             responses=error_responses(422))
def create_site(body: SiteCreate, key: WriterKey, session: SessionDep) -> SitePublic:
    """Create a site; its CRS must be one pyproj knows."""
    site = service.create(session, team_id=key.team_id, body=body)
    audit.record(session, key=key, action="site.create", target_type="site", target_id=site.id,
                 details={"name": site.name})
    return present(site)


@router.get("/v1/sites", response_model=Page[SitePublic], responses=LINK_HEADER)
def list_sites(key: CurrentKey, session: SessionDep, paging: PagingDep) -> dict:
    """List the team's sites, oldest first."""
    return paging.rows(session, service.sites_query(team_id=key.team_id), present)


@router.get("/v1/sites/{site_id}", response_model=SitePublic)
def read_site(site_id: str, key: CurrentKey, session: SessionDep) -> SitePublic:
    """Return one site."""
    site = service.get(session, team_id=key.team_id, site_id=site_id)
    if site is None:
        raise not_found("site", site_id)
    return present(site)


@router.patch("/v1/sites/{site_id}", response_model=SitePublic, responses=error_responses(422))
def update_site(site_id: str, body: SiteUpdate, key: CurrentKey,
                session: SessionDep) -> SitePublic:
    """Rename a site or change its description."""
    site = service.get(session, team_id=key.team_id, site_id=site_id)
    if site is None:
        raise not_found("site", site_id)
    require_writer(key)
    site = service.update(session, site=site, body=body)
    audit.record(session, key=key, action="site.update", target_type="site", target_id=site.id,
                 details=body.model_dump(exclude_unset=True))
    return present(site)


@router.delete("/v1/sites/{site_id}", status_code=204)
def delete_site(site_id: str, key: CurrentKey, session: SessionDep,
                store: StoreDep) -> Response:
    """Delete a site, its structures, their jobs and every object those jobs stored."""
    site = service.get(session, team_id=key.team_id, site_id=site_id)
    if site is None:
        raise not_found("site", site_id)
    require_writer(key)
    removed = service.delete(session, site=site, store=store)
    audit.record(session, key=key, action="site.delete", target_type="site", target_id=site_id,
                 details={"name": site.name, **removed})
    return Response(status_code=204)
