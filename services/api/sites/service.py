from __future__ import annotations

from sqlalchemy import Select, select
from sqlalchemy.orm import Session

from pirqa.db import Site, Structure, utcnow
from pirqa.errors import PirqaInputError
from pirqa.sanitize import clean_name
from pirqa.storage import ObjectStore
from services.api.sites.schemas import SiteCreate, SiteUpdate


class CrsError(PirqaInputError):
    """A coordinate reference system pyproj does not know."""


def normalise_crs(crs: str) -> tuple[int | None, str, str]:
    """Return (EPSG code or None, WKT, name) of a CRS given as code, WKT or PROJ string."""
    from pyproj import CRS
    from pyproj.exceptions import CRSError

    text = crs.strip()
    try:
        parsed = CRS.from_user_input(int(text) if text.isdigit() else text)
    except (CRSError, ValueError, TypeError) as exc:
        raise CrsError(f"unknown coordinate reference system {crs!r} ({exc}); give an EPSG "
                       "code such as 'EPSG:32719', a WKT or a PROJ string", source="crs") from None
    return parsed.to_epsg(), parsed.to_wkt(), parsed.name


def get(session: Session, *, team_id: str, site_id: str) -> Site | None:
    site = session.get(Site, site_id)
    return site if site is not None and site.team_id == team_id else None


def sites_query(*, team_id: str) -> Select:
    """The team's sites, oldest first."""
    return select(Site).where(Site.team_id == team_id).order_by(Site.created_at, Site.id)


def create(session: Session, *, team_id: str, body: SiteCreate) -> Site:
    epsg, wkt, _name = normalise_crs(body.crs)
    now = utcnow()
    site = Site(team_id=team_id, name=clean_name(body.name, field="name"),
                crs=body.crs.strip(), crs_epsg=epsg,
                crs_wkt=wkt, description=body.description, created_at=now, updated_at=now)
    session.add(site)
    session.commit()
    return site


def update(session: Session, *, site: Site, body: SiteUpdate) -> Site:
    changes = body.model_dump(exclude_unset=True)
    if changes.get("name") is not None:
        site.name = clean_name(changes["name"], field="name")
    if "description" in changes:
        site.description = changes["description"]
    site.updated_at = utcnow()
    session.commit()
    return site


def delete(session: Session, *, site: Site, store: ObjectStore) -> dict[str, int]:
    """Delete the site with its structures and their jobs; then their objects."""
    from services.api.structures import service as structures

    ids = list(session.scalars(select(Structure.id).where(Structure.site_id == site.id)))
    prefixes = structures.delete_jobs_of(session, structure_ids=ids)
    session.delete(site)
    session.commit()
    objects = structures.delete_objects(store, prefixes)
    return {"structures": len(ids), "jobs": len(prefixes), "objects": objects}
