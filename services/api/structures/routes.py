from __future__ import annotations

from fastapi import APIRouter, Response

from pirqa.db import Site, Structure, Upload
from services.api.audit import service as audit
from services.api.deps import CurrentKey, SessionDep, StoreDep, require_writer
from services.api.errors import COMMON_ERRORS, error_responses, not_found
from services.api.pagination import LINK_HEADER, Page, PagingDep
from services.api.sites import service as sites
from services.api.structures import service
from services.api.structures.schemas import (
    StructureCreate,
    StructurePublic,
    StructuresImport,
    StructureUpdate,
)
from services.api.uploads import service as uploads

router = APIRouter(tags=["structures"], responses=error_responses(*COMMON_ERRORS, 403, 404))


def _structure(session, key, structure_id: str) -> Structure:
    row = service.get(session, team_id=key.team_id, structure_id=structure_id)
    if row is None:
        raise not_found("structure", structure_id)
    return row


def _site_and_upload(session, key, site_id: str,
                     upload_id: str | None) -> tuple[Site, Upload | None]:
    """The site to add structures to (a writer's) and the upload they were drawn on."""
    site = sites.get(session, team_id=key.team_id, site_id=site_id)
    if site is None:
        raise not_found("site", site_id)
    require_writer(key)
    upload = None
    if upload_id is not None:
        upload = uploads.get(session, team_id=key.team_id, upload_id=upload_id)
        if upload is None:
            raise not_found("upload", upload_id)
    return site, upload


@router.post("/v1/sites/{site_id}/structures", response_model=StructurePublic, status_code=201,
             responses=error_responses(422))
def create_structure(site_id: str, body: StructureCreate, key: CurrentKey,
                     session: SessionDep) -> Structure:
    """Add a structure to a site; its footprint is validated as the MCOP core needs it.

    With ``upload_id``, a footprint off that upload's cloud is a 422."""
    site, upload = _site_and_upload(session, key, site_id, body.upload_id)
    row = service.create(session, site=site, body=body, upload=upload)
    audit.record(session, key=key, action="structure.create", target_type="structure",
                 target_id=row.id, details={"site_id": site.id, "name": row.name})
    return row


@router.post("/v1/sites/{site_id}/structures/import", response_model=Page[StructurePublic],
             status_code=201, responses=error_responses(422))
def import_structures(site_id: str, body: StructuresImport, key: CurrentKey,
                      session: SessionDep) -> dict:
    """Add every named structure of a footprint collection to a site, all or none.

    The same rules as ``pirqa project --footprint``: each Feature named, no two names alike."""
    site, upload = _site_and_upload(session, key, site_id, body.upload_id)
    rows = service.create_many(session, site=site, body=body, upload=upload)
    for row in rows:
        audit.record(session, key=key, action="structure.create", target_type="structure",
                     target_id=row.id, details={"site_id": site.id, "name": row.name},
                     commit=False)
    session.commit()
    return {"items": rows, "total": len(rows), "next": None}


@router.get("/v1/sites/{site_id}/structures", response_model=Page[StructurePublic],
            responses=LINK_HEADER)
def list_structures(site_id: str, key: CurrentKey, session: SessionDep,
                    paging: PagingDep) -> dict:
    """List a site's structures, oldest first."""
    site = sites.get(session, team_id=key.team_id, site_id=site_id)
    if site is None:
        raise not_found("site", site_id)
    return paging.rows(session, service.structures_query(site=site))


@router.get("/v1/structures/{structure_id}", response_model=StructurePublic)
def read_structure(structure_id: str, key: CurrentKey, session: SessionDep) -> Structure:
    """Return one structure."""
    return _structure(session, key, structure_id)


@router.patch("/v1/structures/{structure_id}", response_model=StructurePublic,
              responses=error_responses(422))
def update_structure(structure_id: str, body: StructureUpdate, key: CurrentKey,
                     session: SessionDep) -> Structure:
    """Change a structure's name, footprint, expected height or notes."""
    row = _structure(session, key, structure_id)
    require_writer(key)
    row = service.update(session, structure=row, body=body)
    audit.record(session, key=key, action="structure.update", target_type="structure",
                 target_id=row.id, details={"fields": sorted(body.model_dump(exclude_unset=True))})
    return row


@router.delete("/v1/structures/{structure_id}", status_code=204)
def delete_structure(structure_id: str, key: CurrentKey, session: SessionDep,
                     store: StoreDep) -> Response:
    """Delete a structure with its jobs and every object they stored."""
    row = _structure(session, key, structure_id)
    require_writer(key)
    removed = service.delete(session, structure=row, store=store)
    audit.record(session, key=key, action="structure.delete", target_type="structure",
                 target_id=structure_id, details={"name": row.name, **removed})
    return Response(status_code=204)
