from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query, Response

from pirqa.db import Structure
from services.api.deps import CurrentKey, SessionDep, require_writer
from services.api.errors import error_responses, not_found
from services.api.sites import service as sites
from services.api.structures import service
from services.api.structures.schemas import StructureCreate, StructurePublic, StructureUpdate

router = APIRouter(tags=["structures"], responses=error_responses(401, 403, 404))


def _structure(session, key, structure_id: str) -> Structure:
    row = service.get(session, team_id=key.team_id, structure_id=structure_id)
    if row is None:
        raise not_found("structure", structure_id)
    return row


@router.post("/v1/sites/{site_id}/structures", response_model=StructurePublic, status_code=201,
             responses=error_responses(422))
def create_structure(site_id: str, body: StructureCreate, key: CurrentKey,
                     session: SessionDep) -> Structure:
    """Add a structure to a site; its footprint is validated as the MCOP core needs it."""
    site = sites.get(session, team_id=key.team_id, site_id=site_id)
    if site is None:
        raise not_found("site", site_id)
    require_writer(key)
    return service.create(session, site=site, body=body)


@router.get("/v1/sites/{site_id}/structures", response_model=list[StructurePublic])
def list_structures(site_id: str, key: CurrentKey, session: SessionDep,
                    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
                    offset: Annotated[int, Query(ge=0)] = 0) -> list[Structure]:
    """List a site's structures."""
    site = sites.get(session, team_id=key.team_id, site_id=site_id)
    if site is None:
        raise not_found("site", site_id)
    return service.list_structures(session, site=site, limit=limit, offset=offset)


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
    return service.update(session, structure=row, body=body)


@router.delete("/v1/structures/{structure_id}", status_code=204)
def delete_structure(structure_id: str, key: CurrentKey, session: SessionDep) -> Response:
    """Delete a structure (its jobs stay, without the link)."""
    row = _structure(session, key, structure_id)
    require_writer(key)
    service.delete(session, structure=row)
    return Response(status_code=204)
