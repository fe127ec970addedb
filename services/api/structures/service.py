from __future__ import annotations

from datetime import timedelta
from typing import Any

import sqlalchemy as sa
from sqlalchemy import Select, select
from sqlalchemy.orm import Session

from pirqa.db import Job, Site, Structure, Upload, utcnow
from pirqa.sanitize import clean_name
from pirqa.storage import ObjectStore
from services.api.structures.schemas import StructureCreate, StructuresImport, StructureUpdate


def validate_footprint(obj: dict[str, Any], *, site_crs: str | None
                       ) -> tuple[dict[str, Any], float | None]:
    """Return the footprint as a FeatureCollection in the site's CRS and its expected height.

    A footprint that declares another CRS (GeoJSON ``crs`` member) is reprojected to the
    site's. Raises :class:`pirqa.errors.FootprintError` (a 422) with what is wrong with it.
    """
    from pirqa.mcop.footprint import in_crs, parse_footprint

    fp = parse_footprint(in_crs(obj, site_crs, source="footprint"), source="footprint")
    collection = fp.geojson
    if collection.get("type") == "Feature":
        collection = {"type": "FeatureCollection", "features": [collection]}
    return collection, fp.expected_height_m


def get(session: Session, *, team_id: str, structure_id: str) -> Structure | None:
    row = session.get(Structure, structure_id)
    return row if row is not None and row.team_id == team_id else None


def structures_query(*, site: Site) -> Select:
    """A site's structures, oldest first."""
    return (select(Structure).where(Structure.site_id == site.id)
            .order_by(Structure.created_at, Structure.id))


def create(session: Session, *, site: Site, body: StructureCreate,
           upload: Upload | None = None) -> Structure:
    """Add a structure; with ``upload`` (the one it was drawn on), its footprint must lie on
    that upload's cloud."""
    from services.api.uploads.service import check_footprint_on

    footprint, height = validate_footprint(body.footprint, site_crs=site.crs)
    if upload is not None:
        check_footprint_on(upload, footprint)
    now = utcnow()
    row = Structure(team_id=site.team_id, site_id=site.id,
                    name=clean_name(body.name, field="name"),
                    footprint=footprint,
                    expected_height_m=body.expected_height_m if body.expected_height_m
                    is not None else height,
                    notes=body.notes, created_at=now, updated_at=now)
    session.add(row)
    session.commit()
    return row


MAX_IMPORT = 1000  # structures one import may create


def create_many(session: Session, *, site: Site, body: StructuresImport,
                upload: Upload | None = None) -> list[Structure]:
    """Add every named structure of a footprint collection, all or none (a duplicate name,
    a bad footprint or one off ``upload``'s cloud creates nothing)."""
    from pirqa.mcop.footprint import split_footprints
    from services.api.errors import Invalid
    from services.api.uploads.service import check_footprint_on

    features = body.footprints.get("features")
    if isinstance(features, list) and len(features) > MAX_IMPORT:
        raise Invalid(f"footprints: {len(features)} features, more than the {MAX_IMPORT} one "
                      "import may create; split the collection")
    parts = split_footprints(body.footprints, site.crs, source="footprints")
    now = utcnow()
    rows = []
    for i, (name, _folder, fp) in enumerate(parts):
        collection = fp.geojson
        if upload is not None:
            try:
                check_footprint_on(upload, collection)
            except Invalid as exc:
                raise Invalid(f"structure {name!r}: {exc.message}", code=exc.code) from None
        rows.append(Structure(team_id=site.team_id, site_id=site.id,
                              name=clean_name(name, field="name"), footprint=collection,
                              expected_height_m=fp.expected_height_m,
                              # a microsecond apart: the site lists them in the file's order
                              created_at=now + timedelta(microseconds=i), updated_at=now))
    session.add_all(rows)
    session.commit()
    return rows


def update(session: Session, *, structure: Structure, body: StructureUpdate) -> Structure:
    changes = body.model_dump(exclude_unset=True)
    if changes.get("footprint") is not None:
        site = session.get(Site, structure.site_id)
        structure.footprint, height = validate_footprint(
            changes["footprint"], site_crs=site.crs if site is not None else None)
        if "expected_height_m" not in changes and height is not None:
            structure.expected_height_m = height
    if changes.get("name") is not None:
        structure.name = clean_name(changes["name"], field="name")
    if "expected_height_m" in changes:
        structure.expected_height_m = changes["expected_height_m"]
    if "notes" in changes:
        structure.notes = changes["notes"]
    structure.updated_at = utcnow()
    session.commit()
    return structure


def delete_jobs_of(session: Session, *, structure_ids: list[str]) -> list[str]:
    """Delete (without committing) the jobs of these structures; return their object prefixes.

    A running job's worker notices at its next heartbeat or progress report that its row is
    gone and stops; anything it stores after this is swept by the retention task.
    """
    if not structure_ids:
        return []
    rows = session.execute(select(Job.id, Job.team_id).where(
        Job.structure_id.in_(structure_ids))).all()
    if rows:
        session.execute(sa.delete(Job).where(Job.id.in_([r.id for r in rows]))
                        .execution_options(synchronize_session=False))
    return [f"teams/{team_id}/jobs/{job_id}/" for job_id, team_id in rows]


def delete_objects(store: ObjectStore, prefixes: list[str]) -> int:
    """Delete every object under the prefixes (after the rows are gone: at worst an object
    outlives its row, and retention sweeps it, never the other way round)."""
    return sum(store.delete_prefix(prefix) for prefix in prefixes)


def delete(session: Session, *, structure: Structure, store: ObjectStore) -> dict[str, int]:
    """Delete the structure and its jobs, then the jobs' objects."""
    prefixes = delete_jobs_of(session, structure_ids=[structure.id])
    session.delete(structure)
    session.commit()
    return {"jobs": len(prefixes), "objects": delete_objects(store, prefixes)}
