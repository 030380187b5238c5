"""nuPlan GPKG maps without nuplan-devkit: read once per location, queried per scene.

Format, as nuplan-devkit reads it (``nuplan/database/maps_db/gpkg_mapsdb.py``,
``nuplan/common/maps/nuplan_map/{nuplan_map,lane,lane_connector,roadblock}.py``):

- ``MAPS/nuplan-maps-v1.0.json`` maps a location to its version; the map is
  ``MAPS/<location>/<version>/map.gpkg``;
- layers are stored in WGS84 lon/lat and re-projected to the ``projectedCoordSystem`` of the
  ``meta`` layer (a UTM zone); an object's id is its GPKG feature id (fid);
- lanes: ``lanes_polygons`` (roadblock ``lane_group_fid``, ``speed_limit_mps``), centreline
  the ``baseline_paths`` row whose ``lane_fid`` is the lane's fid;
- lane connectors: ``lane_connectors`` LineStrings (``exit_lane_fid`` = upstream lane,
  ``entry_lane_fid`` = downstream lane, roadblock ``lane_group_connector_fid``), centreline
  the ``baseline_paths`` row with that ``lane_connector_fid``, polygon the
  ``gen_lane_connectors_scaled_width_polygons`` row with that ``lane_connector_fid``;
- roadblocks ``lane_groups_polygons``, roadblock connectors ``lane_group_connectors``,
  ``intersections``, ``carpark_areas``; nullable integer columns read as float with NaN.

The drivable area is what NAVSIM's PDM scorer counts as drivable: roadblock, intersection
and car-park polygons (roadblock connectors are not in it; nuPlan keeps them inside
intersections). A map object is "near" when its geometry intersects the global
axis-aligned square of half-size ``radius`` around the ego, like the devkit's
``get_proximal_map_objects``; whole objects are kept.

Layers are read with pyogrio (GDAL bindings that return numpy arrays and WKB, no
geopandas or fiona needed), geometries are shapely 2 arrays indexed by an ``STRtree``, and
pyproj does the WGS84 -> UTM step.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .pickles import NavsimDataError

MAP_VERSION_FILE = "nuplan-maps-v1.0.json"  # NAVSIM's map_version "nuplan-maps-v1.0"
MAP_LAYERS = (
    "lanes_polygons",
    "lane_connectors",
    "gen_lane_connectors_scaled_width_polygons",
    "baseline_paths",
    "lane_groups_polygons",
    "lane_group_connectors",
    "intersections",
    "carpark_areas",
)
# Layers a map may lack (then it has none of those objects; connector polygons are then drawn
# from their centrelines).
OPTIONAL_LAYERS = (
    "gen_lane_connectors_scaled_width_polygons",
    "lane_group_connectors",
    "intersections",
    "carpark_areas",
)
DRIVABLE_LAYERS = ("lane_groups_polygons", "intersections", "carpark_areas")
DEFAULT_LANE_WIDTH = 3.5  # metres: polygon of a lane connector the map gives none for
_SEAM = 0.05  # metres: centreline vertices closer than this at a joint are one vertex
_FLIP_EVIDENCE = 1.0  # metres: how much closer the wrong end must lie before a centreline is reversed


def map_file(maps_root, location: str) -> Path:
    """``MAPS/<location>/<version>/map.gpkg`` of a map location.

    Raises:
        NavsimDataError: naming the maps root when the version file, the location or the
            GPKG is missing.
    """
    root = Path(maps_root)
    versions = root / MAP_VERSION_FILE
    if not versions.is_file():
        raise NavsimDataError(
            versions,
            "nuPlan map version file is missing; --maps-root (NUPLAN_MAPS_ROOT) must be the folder "
            "holding nuplan-maps-v1.0.json and one folder per map location",
            kind="map",
        )
    try:
        table = json.loads(versions.read_text())
    except json.JSONDecodeError as error:
        raise NavsimDataError(versions, f"not valid JSON: {error}", kind="map") from None
    if location not in table:
        raise NavsimDataError(
            versions,
            f"map location {location!r} is not under the maps root {str(root)!r} "
            f"(known: {', '.join(sorted(table)) or 'none'}); download the nuPlan maps for it",
            kind="map",
        )
    version = table[location].get("version") if isinstance(table[location], dict) else None
    path = root / location / str(version) / "map.gpkg"
    if not version or not path.is_file():
        raise NavsimDataError(
            path,
            f"map of location {location!r} (version {version!r}) is not under the maps root; "
            "download the nuPlan maps again",
            kind="map",
        )
    return path


@dataclass
class LaneElement:
    """A lane or lane connector with its geometry in global map coordinates."""

    fid: int
    is_connector: bool
    roadblock: str  # lane_group_fid or lane_group_connector_fid, as the devkit's string id
    speed_limit: float  # m/s, 0 = unknown
    centerline: np.ndarray  # (P, 2) in the direction of travel
    polygon: np.ndarray  # (V, 2) exterior ring, open
    successors: list[int] = field(default_factory=list)  # indices into NuPlanMap.elements
    predecessors: list[int] = field(default_factory=list)


def _exterior(geometry) -> np.ndarray:
    """The open exterior ring ``(V, 2)`` of a polygon (the largest part of a multi-polygon)."""
    import shapely

    if geometry is None or shapely.is_empty(geometry):
        return np.zeros((0, 2))
    if shapely.get_type_id(geometry) == 6:  # MultiPolygon
        parts = shapely.get_parts(geometry)
        geometry = parts[int(np.argmax(shapely.area(parts)))]
    ring = shapely.get_coordinates(shapely.get_exterior_ring(geometry))
    return ring[:-1] if len(ring) > 1 and np.array_equal(ring[0], ring[-1]) else ring


def hole_free_parts(geometry) -> list[np.ndarray]:
    """A polygon or multi-polygon as open exterior rings of pieces without holes (same union).

    A piece with a hole is cut along the vertical line through the hole's representative
    point until none is left, since the schema stores polygons as plain vertex lists.
    """
    import shapely
    from shapely.ops import split

    pending = list(shapely.get_parts(geometry)) if geometry is not None else []
    parts = []
    while pending:
        piece = pending.pop()
        if piece.is_empty or piece.area <= 0:
            continue
        if shapely.get_type_id(piece) != 3:  # not a Polygon (a GeometryCollection from a cut)
            pending.extend(shapely.get_parts(piece))
            continue
        if not piece.interiors:
            parts.append(_exterior(piece))
            continue
        x = shapely.Polygon(piece.interiors[0]).representative_point().x
        lo, hi = piece.bounds[1] - 1.0, piece.bounds[3] + 1.0
        pending.extend(shapely.get_parts(split(piece, shapely.LineString([(x, lo), (x, hi)]))))
    return [p for p in parts if len(p) >= 3]


class _Layer:
    """One GPKG layer: fids, shapely geometries in map coordinates, attribute columns, an STRtree."""

    def __init__(self, fids: np.ndarray, geometries: np.ndarray, columns: dict[str, np.ndarray]):
        import shapely

        self.fids = np.asarray(fids, dtype=np.int64)
        self.geometries = geometries
        self.columns = columns
        self.tree = shapely.STRtree(geometries)
        self.index = {int(f): i for i, f in enumerate(self.fids)}

    def near(self, box) -> np.ndarray:
        """Indices of the geometries intersecting ``box``, sorted."""
        return np.sort(self.tree.query(box, predicate="intersects"))

    def column(self, name: str, default=np.nan) -> np.ndarray:
        return self.columns.get(name, np.full(len(self.fids), default))


def _int_or_none(value) -> int | None:
    """A nullable integer column value (float NaN when null) as an int or None."""
    if value is None:
        return None
    try:
        number = float(value)
    except (TypeError, ValueError):
        return None
    return None if math.isnan(number) else int(number)


class NuPlanMap:
    """One nuPlan map location, read once, with spatial indexes for per-scene queries."""

    def __init__(self, maps_root, location: str):
        try:
            import pyogrio
            import pyproj
        except ImportError as error:
            raise ImportError(
                f'reading nuPlan maps needs pyogrio and pyproj ({error}); install them with: pip install -e ".[navsim]"'
            ) from None
        import shapely

        self.location = location
        self.path = map_file(maps_root, location)
        try:
            meta = pyogrio.raw.read(self.path, layer="meta")
            keys, values = (list(column) for column in meta[3])
            crs = dict(zip(keys, values))["projectedCoordSystem"]
            transformer = pyproj.Transformer.from_crs("EPSG:4326", crs, always_xy=True)
        except Exception as error:  # GDAL, pyproj and missing-key errors alike
            raise NavsimDataError(
                self.path, f"cannot read the map's projection from its meta layer ({error})", kind="map"
            ) from None
        self.crs = str(crs)

        def project(xy: np.ndarray) -> np.ndarray:
            x, y = transformer.transform(xy[:, 0], xy[:, 1])
            return np.column_stack([x, y])

        self.layers: dict[str, _Layer] = {}
        present = {str(name) for name, _ in pyogrio.list_layers(self.path)}
        missing = [name for name in MAP_LAYERS if name not in present and name not in OPTIONAL_LAYERS]
        if missing:
            raise NavsimDataError(
                self.path,
                f"map lacks layer(s) {', '.join(missing)}; is it a nuPlan map? download it again",
                kind="map",
            )
        for name in MAP_LAYERS:
            if name not in present:  # an optional layer: no such objects here
                self.layers[name] = _Layer(np.zeros(0, np.int64), np.array([], dtype=object), {})
                continue
            try:
                info, fids, wkb, values = pyogrio.raw.read(self.path, layer=name, return_fids=True)
            except Exception as error:
                raise NavsimDataError(
                    self.path, f"cannot read map layer {name!r} ({error})", kind="map"
                ) from None
            geometries = shapely.from_wkb(wkb) if wkb is not None else np.array([], dtype=object)
            geometries = shapely.transform(geometries, project)
            columns = {str(column): data for column, data in zip(info["fields"], values)}
            self.layers[name] = _Layer(fids, geometries, columns)
        self._build_lanes()
        self._drivable = {
            name: [hole_free_parts(g) for g in self.layers[name].geometries] for name in DRIVABLE_LAYERS
        }
        for name in DRIVABLE_LAYERS:
            shapely.prepare(self.layers[name].geometries)

    # ------------------------------------------------------------------ lane graph
    def _build_lanes(self) -> None:
        import shapely

        paths = self.layers["baseline_paths"]
        by_lane, by_connector = {}, {}
        for i, (lane, connector) in enumerate(
            zip(paths.column("lane_fid"), paths.column("lane_connector_fid"))
        ):
            if _int_or_none(lane) is not None:
                by_lane.setdefault(_int_or_none(lane), i)
            elif _int_or_none(connector) is not None:
                by_connector.setdefault(_int_or_none(connector), i)
        self.elements: list[LaneElement] = []
        self.lane_index: dict[int, int] = {}
        self.connector_index: dict[int, int] = {}

        lanes = self.layers["lanes_polygons"]
        for i, fid in enumerate(lanes.fids):
            fid = int(fid)
            if fid not in by_lane:
                continue  # a lane without a baseline path has no direction; the devkit fails on it too
            self.lane_index[fid] = len(self.elements)
            self.elements.append(
                LaneElement(
                    fid=fid,
                    is_connector=False,
                    roadblock=str(_int_or_none(lanes.column("lane_group_fid")[i])),
                    speed_limit=_speed(lanes.column("speed_limit_mps")[i]),
                    centerline=shapely.get_coordinates(paths.geometries[by_lane[fid]]),
                    polygon=_exterior(lanes.geometries[i]),
                )
            )
        connectors = self.layers["lane_connectors"]
        polygons = self.layers["gen_lane_connectors_scaled_width_polygons"]
        polygon_of = {}
        for i, owner in enumerate(polygons.column("lane_connector_fid")):
            if _int_or_none(owner) is not None:
                polygon_of.setdefault(_int_or_none(owner), i)
        links = []
        for i, fid in enumerate(connectors.fids):
            fid = int(fid)
            line = paths.geometries[by_connector[fid]] if fid in by_connector else connectors.geometries[i]
            centerline = shapely.get_coordinates(line)
            if len(centerline) < 2:
                continue
            if fid in polygon_of:
                polygon = _exterior(polygons.geometries[polygon_of[fid]])
            else:
                polygon = _exterior(shapely.buffer(line, DEFAULT_LANE_WIDTH / 2, cap_style="flat"))
            self.connector_index[fid] = len(self.elements)
            self.elements.append(
                LaneElement(
                    fid=fid,
                    is_connector=True,
                    roadblock=str(_int_or_none(connectors.column("lane_group_connector_fid")[i])),
                    speed_limit=_speed(connectors.column("speed_limit_mps")[i]),
                    centerline=centerline,
                    polygon=polygon,
                )
            )
            links.append(
                (
                    self.connector_index[fid],
                    _int_or_none(connectors.column("exit_lane_fid")[i]),
                    _int_or_none(connectors.column("entry_lane_fid")[i]),
                )
            )
        for connector, upstream, downstream in links:
            if upstream in self.lane_index:
                self.elements[self.lane_index[upstream]].successors.append(connector)
                self.elements[connector].predecessors.append(self.lane_index[upstream])
            if downstream in self.lane_index:
                self.elements[connector].successors.append(self.lane_index[downstream])
                self.elements[self.lane_index[downstream]].predecessors.append(connector)
        self.num_reversed = self._orient()

    def _orient(self) -> int:
        """Reverse centrelines stored against the direction of travel; returns how many were.

        The direction is read from the lane graph: a centreline ends at its successors'
        polygons and starts at its predecessors' (nuPlan's baseline paths already run this
        way; this guards against a map that does not). Vectorised over every graph edge.
        """
        import shapely

        links = [(i, j, 1.0) for i, e in enumerate(self.elements) for j in e.successors]
        links += [(i, j, -1.0) for i, e in enumerate(self.elements) for j in e.predecessors]
        if not links:
            return 0
        polygons = np.array(
            [shapely.Polygon(e.polygon) if len(e.polygon) >= 3 else shapely.Polygon() for e in self.elements]
        )
        owner, neighbour, sign = (np.array(column) for column in zip(*links))
        starts = shapely.points(np.array([self.elements[i].centerline[0] for i in owner]))
        ends = shapely.points(np.array([self.elements[i].centerline[-1] for i in owner]))
        gap = shapely.distance(polygons[neighbour], starts) - shapely.distance(polygons[neighbour], ends)
        gap = np.where(np.isfinite(gap), gap, 0.0)  # an empty polygon says nothing
        score = np.bincount(owner, weights=sign * gap, minlength=len(self.elements))
        flipped = np.flatnonzero(score < -_FLIP_EVIDENCE)
        for index in flipped:
            self.elements[index].centerline = self.elements[index].centerline[::-1].copy()
        return len(flipped)

    # ------------------------------------------------------------------ queries
    @staticmethod
    def _box(x: float, y: float, radius: float):
        import shapely

        return shapely.box(x - radius, y - radius, x + radius, y + radius)

    def near_elements(self, x: float, y: float, radius: float) -> list[int]:
        """Indices (into ``elements``) of lanes and lane connectors near ``(x, y)``."""
        box = self._box(x, y, radius)
        found = []
        for name, table in (("lanes_polygons", self.lane_index), ("lane_connectors", self.connector_index)):
            layer = self.layers[name]
            for i in layer.near(box):
                index = table.get(int(layer.fids[i]))
                if index is not None:
                    found.append(index)
        return found

    def near_polygons(self, layer: str, x: float, y: float, radius: float) -> list[int]:
        """Indices into ``layers[layer]`` of the polygons near ``(x, y)``."""
        return self.layers[layer].near(self._box(x, y, radius)).tolist()

    def drivable_parts(self, layer: str, index: int) -> list[np.ndarray]:
        """Hole-free exterior rings of drivable polygon ``index`` of ``layer`` (global coordinates)."""
        return self._drivable[layer][index]

    def drivable_mask(self, points: np.ndarray) -> np.ndarray:
        """``(N,)`` bool: whether each global point lies in the drivable area (boundary included)."""
        import shapely

        x, y = points[:, 0], points[:, 1]
        lo, hi = points.min(axis=0), points.max(axis=0)
        box = shapely.box(lo[0], lo[1], hi[0], hi[1])
        inside = np.zeros(len(points), dtype=bool)
        for name in DRIVABLE_LAYERS:
            layer = self.layers[name]
            for i in layer.near(box):
                inside |= shapely.intersects_xy(layer.geometries[i], x, y)
        return inside

    def connector_polygon(self, fid: int) -> np.ndarray | None:
        """Global polygon of lane connector ``fid`` (None when the map has no such connector)."""
        index = self.connector_index.get(int(fid))
        return None if index is None else self.elements[index].polygon


def _speed(value) -> float:
    try:
        value = float(value)
    except (TypeError, ValueError):
        return 0.0
    return value if math.isfinite(value) and value > 0 else 0.0


_MAPS: dict[tuple[str, str], NuPlanMap] = {}


def get_map(maps_root, location: str) -> NuPlanMap:
    """The map of ``location``, read on first use and kept for the process's lifetime."""
    key = (str(Path(maps_root).resolve()), location)
    if key not in _MAPS:
        _MAPS[key] = NuPlanMap(maps_root, location)
    return _MAPS[key]
