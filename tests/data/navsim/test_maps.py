"""The nuPlan map reader on the sample map's second region: a rotated, signalised 4-way intersection."""

from __future__ import annotations

import numpy as np
import pytest
import shapely

from read_vla.data.navsim.maps import NuPlanMap, hole_free_parts
from read_vla.data.navsim.pickles import NavsimDataError
from read_vla.data.navsim.rows import RowOptions, scene_map
from read_vla.data.navsim.scenes import to_ego_points
from read_vla.field.grid import FieldGrid

from .conftest import LOCATION, SAMPLE, _require_sample

INTERSECTION = 80003  # the signalised one, its approaches rotated by about 63 degrees
APPROACH_LANE = 20013  # north-east bound, ends at the intersection
LEFT_TURN = 30009  # 20013 -> 20027 through the intersection (roadblock connector 50005)


@pytest.fixture(scope="module")
def nuplan_map():
    _require_sample()
    return NuPlanMap(SAMPLE / "maps", LOCATION)


def _frame_on(nuplan_map, lane_fid: int, metres_before_end: float, **extra) -> dict:
    """A frame dict with the ego on ``lane_fid``'s centreline, heading along it."""
    line = nuplan_map.elements[nuplan_map.lane_index[lane_fid]].centerline
    length = shapely.LineString(line).length
    point = shapely.LineString(line).interpolate(length - metres_before_end)
    ahead = shapely.LineString(line).interpolate(length - metres_before_end + 1.0)
    heading = np.arctan2(ahead.y - point.y, ahead.x - point.x)
    return {
        "token": "0" * 16,
        "ego2global_translation": np.array([point.x, point.y, 0.0]),
        "ego2global_rotation": np.array([np.cos(heading / 2), 0.0, 0.0, np.sin(heading / 2)]),
        **extra,
    }


def test_centrelines_run_in_the_direction_of_travel(nuplan_map):
    lanes = nuplan_map.layers["lane_connectors"]
    assert nuplan_map.num_reversed == 0
    for i, fid in enumerate(lanes.fids):
        connector = nuplan_map.elements[nuplan_map.connector_index[int(fid)]]
        upstream = nuplan_map.elements[nuplan_map.lane_index[int(lanes.columns["exit_lane_fid"][i])]]
        downstream = nuplan_map.elements[nuplan_map.lane_index[int(lanes.columns["entry_lane_fid"][i])]]
        assert np.linalg.norm(connector.centerline[0] - upstream.centerline[-1]) < 0.5
        assert np.linalg.norm(connector.centerline[-1] - downstream.centerline[0]) < 0.5


def test_a_centreline_stored_backwards_is_turned_around():
    _require_sample()
    nuplan_map = NuPlanMap(SAMPLE / "maps", LOCATION)  # its own copy: this test edits it
    lane = nuplan_map.elements[nuplan_map.lane_index[APPROACH_LANE]]
    connector = nuplan_map.elements[nuplan_map.connector_index[LEFT_TURN]]
    right = [lane.centerline.copy(), connector.centerline.copy()]
    lane.centerline, connector.centerline = lane.centerline[::-1], connector.centerline[::-1]
    assert nuplan_map._orient() == 2
    np.testing.assert_array_equal(lane.centerline, right[0])
    np.testing.assert_array_equal(connector.centerline, right[1])


def test_red_lights_are_the_red_on_route_connectors_polygons(nuplan_map):
    # 30009 and 30010 both leave lane 20013 and share its stop polygon; 30017 (red) is the
    # north arm's, off the route: NAVSIM's PDM observation drops it.
    red, green = LEFT_TURN, 30010
    frame = _frame_on(
        nuplan_map,
        APPROACH_LANE,
        10.0,
        roadblock_ids=["40007", "50005", "40014"],
        traffic_lights=[(red, True), (green, False), (30017, True)],
    )
    fields = scene_map(nuplan_map, frame, RowOptions(), FieldGrid())
    origin = np.array(
        [
            *frame["ego2global_translation"][:2],
            2 * np.arctan2(frame["ego2global_rotation"][3], frame["ego2global_rotation"][0]),
        ]
    )
    expected = to_ego_points(origin, nuplan_map.connector_polygon(red))
    assert len(fields["red_lights"]) == 1
    np.testing.assert_allclose(fields["red_lights"][0], expected, atol=1e-3)
    # The intersection is ahead of the ego: its polygon covers a point 15 m ahead.
    assert any(shapely.Polygon(p).covers(shapely.Point(15.0, 0.0)) for p in fields["intersections"])


def test_route_follows_the_turn_through_the_intersection(nuplan_map):
    frame = _frame_on(
        nuplan_map, APPROACH_LANE, 30.0, roadblock_ids=["40007", "50005", "40014"], traffic_lights=[]
    )
    fields = scene_map(nuplan_map, frame, RowOptions(), FieldGrid())
    route = fields["route"]
    assert abs(route[np.argmin(np.abs(route[:, 0])), 1]) < 0.05  # starts on the ego's lane
    steps = np.diff(route, axis=0)
    turn = np.arctan2(steps[-1, 1], steps[-1, 0])
    assert turn > 1.2  # ends heading left: the left turn 30009 into 20027, not straight on
    on_route = [lane for lane in fields["lanes"] if lane["on_route"]]
    assert len(on_route) == 2 + 1 + 2  # both lanes of 40007, connector 30009, both lanes of 40014
    # Every lane's first step points along its own direction of travel in the ego frame too.
    ego_lane = min(fields["lanes"], key=lambda lane: np.abs(lane["centerline"]).sum(axis=1).min())
    direction = np.diff(ego_lane["centerline"], axis=0)[0]
    assert direction[0] > 0.9 * np.linalg.norm(direction)


def test_non_drivable_follows_the_rotated_roads(nuplan_map):
    frame = _frame_on(nuplan_map, APPROACH_LANE, 40.0, roadblock_ids=["40007"], traffic_lights=[])
    fields = scene_map(nuplan_map, frame, RowOptions(), FieldGrid())
    mask = fields["non_drivable"]
    grid = FieldGrid()
    # Along the ego's own lane (x ahead, y = 0) everything is drivable, 25 m to the side is not.
    row = [i for i in range(grid.height) if grid.x_min + i + 0.5 < 35]
    assert not mask[row, int(-grid.y_min)].any()
    assert mask[row, int(-grid.y_min) + 25].all() or mask[row, int(-grid.y_min) - 25].all()


def test_polygons_with_holes_become_hole_free_parts():
    ring = shapely.Polygon([(0, 0), (10, 0), (10, 10), (0, 10)], holes=[[(4, 4), (6, 4), (6, 6), (4, 6)]])
    parts = hole_free_parts(ring)
    assert len(parts) >= 2
    union = shapely.union_all([shapely.Polygon(p) for p in parts])
    assert union.symmetric_difference(ring).area < 1e-9
    assert not shapely.Point(5, 5).within(union)


def test_unknown_map_location_names_the_maps_root(tmp_path):
    _require_sample()
    with pytest.raises(
        NavsimDataError, match=r"nuplan-maps-v1\.0\.json: map location 'us-xx-nowhere' is not under"
    ):
        NuPlanMap(SAMPLE / "maps", "us-xx-nowhere")
    with pytest.raises(NavsimDataError, match="map version file is missing"):
        NuPlanMap(tmp_path, LOCATION)


def _maps_without(tmp_path, layer: str):
    """A copy of the sample's maps root whose GPKG lacks ``layer`` (dropped with sqlite, as GDAL sees it)."""
    import shutil
    import sqlite3

    root = tmp_path / "maps"
    shutil.copytree(SAMPLE / "maps", root)
    gpkg = next(root.rglob("map.gpkg"))
    gpkg.chmod(0o644)
    with sqlite3.connect(gpkg) as db:
        for (name,) in db.execute(
            "select name from sqlite_master where type = 'trigger' and name like ?", (f"%{layer}%",)
        ):
            db.execute(f'drop trigger "{name}"')
        db.execute(f'drop table if exists "rtree_{layer}_geom"')
        db.execute(f'drop table "{layer}"')
        for table in ("gpkg_contents", "gpkg_geometry_columns", "gpkg_extensions"):
            db.execute(f"delete from {table} where table_name = ?", (layer,))
    return root


def test_a_map_without_car_parks_loads_and_one_without_lanes_is_refused(tmp_path):
    _require_sample()
    no_car_parks = NuPlanMap(_maps_without(tmp_path / "a", "carpark_areas"), LOCATION)
    assert len(no_car_parks.layers["carpark_areas"].fids) == 0 and no_car_parks.elements
    with pytest.raises(NavsimDataError, match=r"map\.gpkg: map lacks layer\(s\) lanes_polygons"):
        NuPlanMap(_maps_without(tmp_path / "b", "lanes_polygons"), LOCATION)


def test_light_states_follow_the_future_frames(nuplan_map):
    # NAVSIM's metric cache reads every frame's lights: our left turn red for the first three
    # slices, then green (and then not listed at all, also not red); 30010 (on the route too)
    # green now and red from t = 3 s; 30017 red throughout but off the route.
    red_then_green, green_then_red, off_route = LEFT_TURN, 30010, 30017
    frames = []
    for k in range(9):
        lights = [(red_then_green, k < 3), (green_then_red, k >= 6), (off_route, True)]
        frames.append({"traffic_lights": lights if k != 5 else [(off_route, True)]})
    current = _frame_on(
        nuplan_map, APPROACH_LANE, 10.0, roadblock_ids=["40007", "50005", "40014", "50006"], **frames[0]
    )
    fields = scene_map(nuplan_map, current, RowOptions(), FieldGrid(), future=frames[1:])
    origin = np.array(
        [
            *current["ego2global_translation"][:2],
            2 * np.arctan2(current["ego2global_rotation"][3], current["ego2global_rotation"][0]),
        ]
    )
    assert len(fields["red_lights"]) == 2
    for zone, connector in zip(fields["red_lights"], (red_then_green, green_then_red)):
        np.testing.assert_allclose(
            zone, to_ego_points(origin, nuplan_map.connector_polygon(connector)), atol=1e-3
        )
    np.testing.assert_array_equal(
        fields["red_light_states"],
        [[1, 1, 1, 0, 0, 0, 0, 0, 0], [0, 0, 0, 0, 0, 0, 1, 1, 1]],
    )
    # Without the future frames every light keeps its current state.
    alone = scene_map(nuplan_map, current, RowOptions(), FieldGrid())
    np.testing.assert_array_equal(alone["red_light_states"], [[1] * 9])
    np.testing.assert_allclose(alone["red_lights"][0], fields["red_lights"][0])
