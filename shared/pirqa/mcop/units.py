"""Lengths in a cloud's own units: settings are given in metres, a survey may be in feet.

A cloud in a feet-based CRS (State Plane in US survey feet, international feet) has its
coordinates in feet: a 0.02 "metre" pixel read as feet is a 6 mm pixel. The projection and the
completion therefore take every length setting in metres and turn it into the cloud's units
here, and their outputs stay in the cloud's units (its CRS is kept). A geographic CRS (degrees)
has no length unit and is refused.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from pirqa.errors import PirqaInputError


@dataclass(frozen=True)
class Units:
    """Metres per unit of a CRS's horizontal and vertical axes, and the horizontal unit's name."""

    horizontal: float = 1.0
    vertical: float = 1.0
    name: str = "metre"

    @property
    def metric(self) -> bool:
        return self.horizontal == 1.0 and self.vertical == 1.0

    def length(self, metres: float | None) -> float | None:
        """A horizontal length in metres, in the cloud's units."""
        return None if metres is None else float(metres) / self.horizontal

    def height(self, metres: float | None) -> float | None:
        """A vertical length in metres, in the cloud's units."""
        return None if metres is None else float(metres) / self.vertical

    def guide(self, guide: Any) -> Any:
        """A guide (height, heights, or a profile of distances and heights) in the cloud's units."""
        if guide is None or self.metric:
            return guide
        if hasattr(guide, "distances_m"):  # a pirqa.mcop.project.GuideProfile (which
            # imports this module: not imported back)
            return type(guide)(tuple(d / self.horizontal for d in guide.distances_m),
                               tuple(h / self.vertical for h in guide.heights_m))
        if isinstance(guide, list | tuple):
            return [float(h) / self.vertical for h in guide]
        return float(guide) / self.vertical


METRES = Units()  # a cloud in metres, or one without a CRS (its own frame)


def crs_units(crs: str | None, *, source: str | None = None) -> Units:
    """The :class:`Units` of ``crs`` (metres when there is no CRS: the cloud's own frame).

    Raises PirqaInputError for a geographic CRS (degrees) or an unparsable one.
    """
    if not crs:
        return METRES
    import pyproj

    try:
        parsed = pyproj.CRS.from_user_input(crs)
    except pyproj.exceptions.CRSError:
        raise PirqaInputError("the cloud's CRS cannot be parsed; give it a projected CRS in "
                              "metres or feet", source=source) from None
    horizontal = vertical = None
    name = "metre"
    for axis in parsed.axis_info:
        if axis.direction in ("up", "down"):
            vertical = axis.unit_conversion_factor
        elif horizontal is None:
            if axis.unit_name in ("degree", "radian", "grad") or parsed.is_geographic:
                raise PirqaInputError(f"the cloud's CRS ({parsed.name}) is geographic, in "
                                      "degrees: reproject the cloud to a projected CRS in "
                                      "metres or feet first", source=source)
            horizontal, name = axis.unit_conversion_factor, axis.unit_name
    horizontal = float(horizontal or 1.0)
    # a 2-D projected CRS says nothing of z: a survey's heights are in its horizontal unit
    return Units(horizontal=horizontal, vertical=float(vertical or horizontal), name=name)


@dataclass(frozen=True)
class Lengths:
    """The length settings of a projection or completion, as jobs and commands take them
    (metres), or as :meth:`to` gives them in a cloud's units. Besides the settings a user
    gives, the method's own fixed lengths: the radius of the arcs that round the footprint's
    corners, how far an open footprint is imaged past each end, and the cell of the evidence
    gate (:func:`pirqa.complete.observed_share`)."""

    pixel_size: float | None = None
    crop_buffer: float = 1.5
    camera_distance: float = 0.25
    guide: Any = None  # a height, heights along the footprint, or a GuideProfile
    corner_radius: float = 0.5
    end_extension: float = 1.0
    observed_cell: float = 0.1

    def to(self, units: Units, *, default_pixel_size: float | None = None) -> Lengths:
        """The same lengths in ``units``. An unset pixel size is chosen from the guide in
        metres, which a cloud in other units only gets by conversion: there it becomes
        ``default_pixel_size`` (metres) first, when one is given."""
        pixel = self.pixel_size
        if pixel is None and not units.metric:
            pixel = default_pixel_size

        def length(metres: float) -> float:
            return float(units.length(metres) or 0.0)

        return Lengths(pixel_size=units.length(pixel), crop_buffer=length(self.crop_buffer),
                       camera_distance=length(self.camera_distance),
                       guide=units.guide(self.guide),
                       corner_radius=length(self.corner_radius),
                       end_extension=length(self.end_extension),
                       observed_cell=length(self.observed_cell))


@dataclass(frozen=True)
class CloudFrame:
    """A structure in its cloud's frame: the footprint in the cloud's CRS and the length
    settings in the cloud's units."""

    units: Units
    footprint: Any  # pirqa.mcop.footprint.Footprint
    lengths: Lengths


def cloud_frame(crs: str | None, footprint: Any, lengths: Lengths, *,
                source: str | None = None, default_pixel_size: float | None = None
                ) -> CloudFrame:
    """Put a footprint and metre settings into the frame of a cloud whose CRS is ``crs``.

    The one path of the workers and of ``pirqa project|complete``: a footprint that declares
    its CRS (GeoJSON ``crs`` member) is reprojected to ``crs`` (refused if ``crs`` is unknown);
    one that declares none is taken to be in the cloud's coordinates. Lengths are converted to
    the CRS's units (feet for a State Plane survey); a geographic CRS is refused.
    """
    from pirqa.mcop.footprint import in_crs, parse_footprint

    units = crs_units(crs, source=source)
    moved = in_crs(footprint.geojson, crs, source="footprint")
    if moved is not footprint.geojson:
        footprint = parse_footprint(moved, source="footprint")
    return CloudFrame(units=units, footprint=footprint,
                      lengths=lengths.to(units, default_pixel_size=default_pixel_size))
