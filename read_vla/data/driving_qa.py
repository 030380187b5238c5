"""Driving questions and answers generated from a scene row's ground truth (stage 1, driving QA).

Every question has a short canonical answer from a closed set (:data:`ANSWERS`), so a model's
reply is scored by exact match. The facts come from the schema's map and agent fields
(``route``, ``lanes``, ``intersections``, ``red_lights``, ``drivable_area``, ``agents``), which
synthetic, NAVSIM and records rows all carry, in the current ego frame (x forward, y left,
metres from the rear axle). A planner never sees these fields; the questions ask it to read
them from the image.

=================  ==========================================  =================================
kind               question                                    answers
=================  ==========================================  =================================
road_bend          which way the road ahead bends              left, straight, right
bend_distance      where that bend starts (asked on bends)     distance bins
junction_distance  how far ahead the next junction is          none, distance bins
junction_exits     which ways lead out of it (when one is      "left and right", "left, straight
                   within ``JUNCTION_RANGE``)                  and right", ...
lead_vehicle       a vehicle in our path within ``LEAD_RANGE`` yes, no
lead_gap           how far ahead it is (when one is within     distance bins
                   ``LEAD_GAP_RANGE``)
pedestrian         pedestrians near our path                   yes, no
traffic_light      the light for our lane                      red, none
side_space_left    drivable space beside us on the left        yes, no
side_space_right   drivable space beside us on the right       yes, no
=================  ==========================================  =================================

"Our path" is the route from its point nearest the ego on. The road ahead is that path up to
where it first enters an intersection: beyond it the way the route goes is the navigation's
choice, which the image does not show (the junction's exits are asked instead). A question
whose facts a row lacks (no route, no drivable area) is not asked.

Generation is a pure function of the row (:func:`driving_qa`); the only randomness is
:func:`balance_pairs`, which subsamples the commoner answers of each kind with a seeded
generator, so a build is deterministic given its seed.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from read_vla.data.schema import NUM_AGENT_SLICES, red_lights_at
from read_vla.geometry import as_polygon, points_in_any

# ---------------------------------------------------------------------------- thresholds
PATH_STEP = 0.5  # metres between the resampled points of the route
BEND_HORIZON = 50.0  # metres of road ahead whose bend is asked about
BEND_MIN_LENGTH = 10.0  # road ahead shorter than this (a junction right ahead): no bend question
BEND_ANGLE = math.radians(15.0)  # heading change over the road ahead that makes a bend
BEND_START_ANGLE = math.radians(5.0)  # heading change that marks where the bend starts
BEND_DISTANCE_BINS = (15.0, 30.0)  # metres: under 15, 15 to 30, 30 to BEND_HORIZON
JUNCTION_RANGE = 60.0  # metres along the path within which a junction is "ahead"
JUNCTION_DISTANCE_BINS = (15.0, 30.0)  # metres: under 15, 15 to 30, 30 to JUNCTION_RANGE
JUNCTION_TOUCH = 3.0  # metres: a lane starting this close to the junction leaves it
EXIT_PROBE = 5.0  # metres along an exit lane at which it must be outside the junction
EXIT_STRAIGHT = math.radians(45.0)  # exits within this of the approach heading go straight
EXIT_BACK = math.radians(135.0)  # exits beyond this turn back (the approach's own road): ignored
LANE_HALF_WIDTH = 2.0  # metres from the path under which an agent is in it
LEAD_RANGE = 30.0  # metres along the path: "a lead vehicle within 30 m"
LEAD_GAP_RANGE = 60.0  # metres along the path within which the lead's gap is asked
LEAD_GAP_BINS = (10.0, 20.0, 30.0)  # metres: under 10, 10 to 20, 20 to 30, 30 to LEAD_GAP_RANGE
PEDESTRIAN_PATH_DISTANCE = 2.5  # metres from the path: a pedestrian "near" it, at any slice
PEDESTRIAN_RANGE = 40.0  # metres along the path
LIGHT_RANGE = 60.0  # metres along the path within which a red stop zone is our light
SIDE_OFFSET = 3.5  # metres beside the ego's centreline where side space is probed (a lane over)
SIDE_PROBES = (0.0, 5.0, 10.0)  # metres ahead of the rear axle where side space is probed
AHEAD_MIN = 0.5  # metres along the path past the ego's point before an agent is "ahead"

NO, YES = "no", "yes"
TURNS = ("left", "straight", "right")


def _bins(edges: Sequence[float], last: float) -> tuple[str, ...]:
    """Answer labels of distance bins: ``("under 15 m", "15 to 30 m", "30 to 60 m")``."""
    labels = [f"under {edges[0]:g} m"]
    bounds = [*edges, last]
    labels += [f"{a:g} to {b:g} m" for a, b in zip(bounds[:-1], bounds[1:])]
    return tuple(labels)


def _exit_answers() -> tuple[str, ...]:
    answers = []
    for mask in range(1, 8):
        ways = [turn for bit, turn in enumerate(TURNS) if mask >> bit & 1]
        answers.append(_join(ways))
    return tuple(answers)


def _join(words: Sequence[str]) -> str:
    return words[0] if len(words) == 1 else ", ".join(words[:-1]) + " and " + words[-1]


BEND_DISTANCES = _bins(BEND_DISTANCE_BINS, BEND_HORIZON)
JUNCTION_DISTANCES = ("none", *_bins(JUNCTION_DISTANCE_BINS, JUNCTION_RANGE))
LEAD_GAPS = _bins(LEAD_GAP_BINS, LEAD_GAP_RANGE)

QUESTIONS = {
    "road_bend": "Which way does the road ahead bend: left, straight or right?",
    "bend_distance": "How far ahead does the road start to bend?",
    "junction_distance": "How far ahead is the next junction?",
    "junction_exits": "Which ways lead out of the junction ahead?",
    "lead_vehicle": f"Is there a vehicle ahead in our path within {LEAD_RANGE:g} m?",
    "lead_gap": "How far ahead is the vehicle in our path?",
    "pedestrian": "Are there pedestrians near our path?",
    "traffic_light": "What is the traffic light for our lane?",
    "side_space_left": "Is there drivable space beside us on the left?",
    "side_space_right": "Is there drivable space beside us on the right?",
}
QUESTION_KINDS = tuple(QUESTIONS)
ANSWERS: dict[str, tuple[str, ...]] = {
    "road_bend": TURNS,
    "bend_distance": BEND_DISTANCES,
    "junction_distance": JUNCTION_DISTANCES,
    "junction_exits": _exit_answers(),
    "lead_vehicle": (YES, NO),
    "lead_gap": LEAD_GAPS,
    "pedestrian": (YES, NO),
    "traffic_light": ("red", "none"),
    "side_space_left": (YES, NO),
    "side_space_right": (YES, NO),
}
# The kinds a tiny base must answer well before it counts as seeing (issue gates).
GATED_KINDS = ("road_bend", "lead_vehicle", "traffic_light")
# A follow-up is asked only when the kind it follows has a certain answer, so being asked it
# tells that answer: in a conversation it always comes after the kind it follows.
FOLLOW_UPS = {"bend_distance": "road_bend", "junction_exits": "junction_distance", "lead_gap": "lead_vehicle"}


@dataclass(frozen=True)
class QAPair:
    """One question about a scene with its canonical answer."""

    kind: str  # one of QUESTION_KINDS
    question: str  # QUESTIONS[kind]
    answer: str  # one of ANSWERS[kind]


def _bin(value: float, edges: Sequence[float], labels: Sequence[str]) -> str:
    return labels[int(np.searchsorted(np.asarray(edges), value, side="right"))]


# ---------------------------------------------------------------------------- the path
@dataclass(frozen=True)
class PathAhead:
    """The route ahead resampled every ``PATH_STEP`` metres from its point nearest the ego."""

    points: np.ndarray  # (P, 2) ego frame
    arc: np.ndarray  # (P,) metres along the path from the ego's point

    @property
    def heading(self) -> np.ndarray:
        """(P,) direction of travel at each point (the last repeats the one before)."""
        delta = np.diff(self.points, axis=0)
        heading = np.arctan2(delta[:, 1], delta[:, 0])
        return np.concatenate([heading, heading[-1:]])

    def locate(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Arc length of the path point nearest each of ``points (N, 2)`` and the distance to it."""
        distance = np.linalg.norm(self.points[None] - np.asarray(points, dtype=np.float64)[:, None], axis=-1)
        nearest = distance.argmin(axis=1)  # (N,)
        return self.arc[nearest], distance[np.arange(len(points)), nearest]


def polyline_path(points) -> PathAhead | None:
    """``points (P, 2)`` resampled every ``PATH_STEP`` metres from the first, or ``None`` when too short."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    if not np.isfinite(points).all():
        raise ValueError("the route or a lane centreline holds non-finite coordinates")
    if len(points) < 2:
        return None
    step = np.hypot(*np.diff(points, axis=0).T)
    points = points[np.concatenate([[True], step > 1e-9])]  # repeated vertices carry no direction
    if len(points) < 2:
        return None
    arc = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(points, axis=0).T))])
    samples = np.arange(0.0, arc[-1] + 1e-9, PATH_STEP)
    if len(samples) < 2:
        return None
    resampled = np.stack(
        [np.interp(samples, arc, points[:, 0]), np.interp(samples, arc, points[:, 1])], axis=1
    )
    return PathAhead(resampled, samples)


def route_path(route) -> PathAhead | None:
    """The path of a row's ``route`` ``(P, 2)`` from its point nearest the ego, or ``None`` when unknown."""
    whole = polyline_path(route)
    if whole is None:
        return None
    start = int(np.argmin(np.hypot(whole.points[:, 0], whole.points[:, 1])))
    if start >= len(whole.points) - 1:
        return None  # the route ends at the ego
    return PathAhead(whole.points[start:], whole.arc[start:] - whole.arc[start])


def _polygons(row: Mapping, name: str) -> list[np.ndarray]:
    return [np.asarray(p, dtype=np.float64).reshape(-1, 2) for p in (row.get(name) or []) if len(p) >= 3]


def junction_entry(path: PathAhead, intersections: Sequence[np.ndarray]) -> tuple[float, np.ndarray] | None:
    """Arc length where the path first enters an intersection, and that intersection's polygon."""
    first = None
    for polygon in intersections:
        inside = points_in_any(path.points, [polygon])  # (P,)
        if inside.any() and (first is None or int(np.argmax(inside)) < first[0]):
            first = (int(np.argmax(inside)), polygon)
    return None if first is None else (float(path.arc[first[0]]), first[1])


# ---------------------------------------------------------------------------- facts
def road_bend(path: PathAhead, end: float) -> tuple[str, float] | None:
    """Direction of the road ahead up to ``end`` metres and where its bend starts.

    Returns:
        ``(turn, start)``: ``"left"``/``"right"`` when the heading at ``end`` differs from the
        heading at the ego's point by more than ``BEND_ANGLE`` (else ``"straight"``), and the
        arc length where it first differs by ``BEND_START_ANGLE``; ``None`` when the road ahead
        is shorter than ``BEND_MIN_LENGTH``.
    """
    end = min(end, BEND_HORIZON, float(path.arc[-1]))
    if end < BEND_MIN_LENGTH:
        return None
    inside = path.arc <= end + 1e-9
    heading = np.unwrap(path.heading[inside])
    change = heading - heading[0]
    total = float(change[-1])
    if abs(total) <= BEND_ANGLE:
        return "straight", math.inf
    start = float(path.arc[inside][int(np.argmax(np.abs(change) > BEND_START_ANGLE))])
    return ("left" if total > 0 else "right"), start


def junction_exits(row: Mapping, polygon: np.ndarray, approach_heading: float) -> str | None:
    """The ways out of the junction ``polygon``: its exit lanes' directions against the approach.

    An exit lane starts within ``JUNCTION_TOUCH`` of the polygon and is outside it
    ``EXIT_PROBE`` metres later; its direction there, against ``approach_heading``, is
    straight within ``EXIT_STRAIGHT``, left or right up to ``EXIT_BACK``, and beyond that the
    road we came on (ignored). ``None`` when no exit lane is found.
    """
    import shapely

    shape = as_polygon(polygon)

    ways = set()
    for lane in row.get("lanes") or []:
        line = np.asarray(lane["centerline"], dtype=np.float64).reshape(-1, 2)
        if len(line) < 2 or shape.distance(shapely.Point(line[0])) > JUNCTION_TOUCH:
            continue
        lane_path = polyline_path(line)
        if lane_path is None or lane_path.arc[-1] < EXIT_PROBE:
            continue
        probe = int(np.searchsorted(lane_path.arc, EXIT_PROBE))
        point = lane_path.points[probe]
        if points_in_any(point[None], [polygon])[0]:
            continue  # a connector through the junction, not a way out of it
        delta = point - lane_path.points[max(0, probe - 2)]
        angle = math.remainder(math.atan2(delta[1], delta[0]) - approach_heading, 2 * math.pi)
        if abs(angle) <= EXIT_STRAIGHT:
            ways.add("straight")
        elif abs(angle) <= EXIT_BACK:
            ways.add("left" if angle > 0 else "right")
    if not ways:
        return None
    return _join([turn for turn in TURNS if turn in ways])


def lead_distance(row: Mapping, path: PathAhead) -> float | None:
    """Arc length to the nearest vehicle ahead whose centre is within ``LANE_HALF_WIDTH`` of the path."""
    agents = row.get("agents") or {}
    boxes = np.asarray(agents.get("boxes", []), dtype=np.float64).reshape(-1, NUM_AGENT_SLICES, 5)
    if not len(boxes):
        return None
    valid = np.asarray(agents.get("valid", np.ones(boxes.shape[:2])), dtype=bool).reshape(len(boxes), -1)
    vehicle = np.array([kind == "vehicle" for kind in agents.get("type", [])], dtype=bool)
    s, lateral = path.locate(boxes[:, 0, :2])  # slice 0: now
    ahead = vehicle & valid[:, 0] & (s > AHEAD_MIN) & (lateral < LANE_HALF_WIDTH) & (s < path.arc[-1])
    return float(s[ahead].min()) if ahead.any() else None


def pedestrian_near_path(row: Mapping, path: PathAhead) -> bool:
    """Whether a pedestrian's centre comes within ``PEDESTRIAN_PATH_DISTANCE`` of the path's first
    ``PEDESTRIAN_RANGE`` metres at any observed slice (now or the next 4 s)."""
    agents = row.get("agents") or {}
    boxes = np.asarray(agents.get("boxes", []), dtype=np.float64).reshape(-1, NUM_AGENT_SLICES, 5)
    walking = np.array([kind == "pedestrian" for kind in agents.get("type", [])], dtype=bool)
    if not walking.any():
        return False
    valid = np.asarray(agents.get("valid", np.ones(boxes.shape[:2])), dtype=bool).reshape(len(boxes), -1)
    points = boxes[walking, :, :2][valid[walking]]  # (N, 2) every observed centre
    if not len(points):
        return False
    s, lateral = path.locate(points)
    return bool(((s <= PEDESTRIAN_RANGE) & (lateral < PEDESTRIAN_PATH_DISTANCE)).any())


def red_light_ahead(row: Mapping, path: PathAhead) -> bool:
    """Whether the path's first ``LIGHT_RANGE`` metres pass through a zone whose light is red now."""
    zones = [np.asarray(z, dtype=np.float64).reshape(-1, 2) for z in red_lights_at(row, 0) if len(z) >= 3]
    if not zones:
        return False
    near = path.points[path.arc <= LIGHT_RANGE]
    return bool(points_in_any(near, zones).any())


def side_space(row: Mapping, side: float) -> str | None:
    """``"yes"`` when every probe ``SIDE_OFFSET`` metres to one side (``side`` +1 left, -1 right)
    lies in the drivable area; ``None`` when the row has no drivable area."""
    drivable = _polygons(row, "drivable_area")
    if not drivable:
        return None
    probes = np.array([[x, side * SIDE_OFFSET] for x in SIDE_PROBES])
    return YES if points_in_any(probes, drivable).all() else NO


# ---------------------------------------------------------------------------- questions
def _pair(kind: str, answer: str) -> QAPair:
    assert answer in ANSWERS[kind], (kind, answer)  # an answer outside its set is a bug here
    return QAPair(kind, QUESTIONS[kind], answer)


def driving_qa(row: Mapping) -> list[QAPair]:
    """The questions a row's ground truth answers, in ``QUESTION_KINDS`` order.

    Args:
        row: a scene row (``read_vla.data.schema``), as a dict of numpy arrays or lists.

    Returns:
        One ``QAPair`` per kind the row can answer: the path kinds need a route, the side
        space kinds a drivable area, ``bend_distance`` a bend, ``junction_exits`` a junction
        within ``JUNCTION_RANGE`` with exit lanes, ``lead_gap`` a vehicle within
        ``LEAD_GAP_RANGE``.
    """
    pairs = []
    path = route_path(row.get("route", []))
    if path is not None:
        entry = junction_entry(path, _polygons(row, "intersections"))
        bend = road_bend(path, entry[0] if entry is not None else BEND_HORIZON)
        if bend is not None:
            pairs.append(_pair("road_bend", bend[0]))
            if bend[0] != "straight":
                pairs.append(_pair("bend_distance", _bin(bend[1], BEND_DISTANCE_BINS, BEND_DISTANCES)))
        if entry is None or entry[0] > JUNCTION_RANGE:
            pairs.append(_pair("junction_distance", "none"))
        else:
            pairs.append(
                _pair("junction_distance", _bin(entry[0], JUNCTION_DISTANCE_BINS, JUNCTION_DISTANCES[1:]))
            )
            index = max(0, int(np.searchsorted(path.arc, entry[0])) - 1)
            exits = junction_exits(row, entry[1], float(path.heading[index]))
            if exits is not None:
                pairs.append(_pair("junction_exits", exits))
        lead = lead_distance(row, path)
        pairs.append(_pair("lead_vehicle", YES if lead is not None and lead <= LEAD_RANGE else NO))
        if lead is not None and lead <= LEAD_GAP_RANGE:
            pairs.append(_pair("lead_gap", _bin(lead, LEAD_GAP_BINS, LEAD_GAPS)))
        pairs.append(_pair("pedestrian", YES if pedestrian_near_path(row, path) else NO))
        pairs.append(_pair("traffic_light", "red" if red_light_ahead(row, path) else "none"))
    for kind, side in (("side_space_left", 1.0), ("side_space_right", -1.0)):
        answer = side_space(row, side)
        if answer is not None:
            pairs.append(_pair(kind, answer))
    return pairs


def conversation_order(kinds: Sequence[str], rng: np.random.Generator) -> list[int]:
    """A random order of one scene's questions in which each follow-up comes right after the kind it follows.

    The questions are grouped (a kind with its follow-ups, in ``QUESTION_KINDS`` order), the
    groups are shuffled, and a follow-up whose kind is not among ``kinds`` stands alone.

    Returns:
        The indices into ``kinds`` in the order asked.
    """
    position = {kind: i for i, kind in enumerate(kinds)}
    groups: dict[int, list[int]] = {}
    for i, kind in enumerate(kinds):
        lead = position.get(FOLLOW_UPS.get(kind, kind), i)
        groups.setdefault(lead, []).append(i)
    ordered = [sorted(members, key=lambda i: (i != lead, i)) for lead, members in groups.items()]
    return [i for g in rng.permutation(len(ordered)) for i in ordered[g]]


def balance_pairs(
    kinds: Sequence[str], answers: Sequence[str], max_ratio: float | None, seed: int
) -> np.ndarray:
    """Which pairs to keep so that no answer of a kind outnumbers its rarest answer by more than ``max_ratio``.

    A kind with a single answer present is kept whole (there is nothing to balance it
    against). The kept pairs of a commoner answer are drawn without replacement with
    ``numpy.random.default_rng(seed)``.

    Args:
        kinds, answers: ``(N,)`` the kind and answer of every pair.
        max_ratio: the largest allowed count of an answer over the rarest answer of its
            kind (>= 1); ``None`` keeps every pair.
        seed: seed of the draw.

    Returns:
        ``(N,)`` bool mask of the pairs kept.
    """
    kinds, answers = np.asarray(kinds, dtype=object), np.asarray(answers, dtype=object)
    keep = np.ones(len(kinds), dtype=bool)
    if max_ratio is None:
        return keep
    if not max_ratio >= 1:
        raise ValueError(f"max_ratio must be >= 1 or None, got {max_ratio}")
    rng = np.random.default_rng(seed)
    for kind in sorted(set(kinds)):
        groups = {
            a: np.flatnonzero((kinds == kind) & (answers == a)) for a in sorted(set(answers[kinds == kind]))
        }
        if len(groups) < 2:
            continue
        cap = int(math.floor(max_ratio * min(len(g) for g in groups.values())))
        for indices in groups.values():
            if len(indices) > cap:
                dropped = rng.choice(indices, size=len(indices) - cap, replace=False)
                keep[dropped] = False
    return keep
