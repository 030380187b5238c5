"""Write the PDM case files of ``tests/eval/pdm/official/``: logs through the sample's map and plans.

Each file holds one log spec (``official_logs.py``), the frames to score and the plans
scored there; ``score_official.py`` adds the official values. Plans are ego-frame poses
at 0.5 .. 4 s, or ``{"logged": true}`` for the logged human trajectory. Existing official
values are kept when a case's log and plans are unchanged.

    python dev/pdm_official/make_cases.py
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
OUT = REPO / "tests" / "eval" / "pdm" / "official"
T = 0.5 * np.arange(1, 9)
LOGGED = {"logged": True}


# ---------------------------------------------------------------------------- plans
def straight(v0: float, accel: float = 0.0, y=None) -> list:
    """Poses along x at speed ``v0`` with constant ``accel`` (stopping at 0 m/s)."""
    if accel < 0:
        stop = -v0 / accel
        t = np.minimum(T, stop)
    else:
        t = T
    x = v0 * t + 0.5 * accel * t**2
    heading = np.zeros(8)
    if y is None:
        y = np.zeros(8)
    else:
        # Heading along the path: the direction of the central differences in time.
        y = np.asarray(y, dtype=np.float64)
        xs, ys = np.concatenate([[0.0], x]), np.concatenate([[0.0], y])
        heading = np.arctan2(np.gradient(ys), np.gradient(xs))[1:]
    return np.round(np.stack([x, y, heading], axis=-1), 4).tolist()


def lane_change(v0: float, dy: float, duration: float, start: float = 0.0) -> list:
    """A smooth (cosine) lateral move of ``dy`` metres over ``duration`` s at speed ``v0``."""
    phase = np.clip((T - start) / duration, 0.0, 1.0)
    y = dy * 0.5 * (1 - np.cos(np.pi * phase))
    return straight(v0, 0.0, y)


# ---------------------------------------------------------------------------- logs
STRAIGHT_ROUTE = ["40001", "50001", "40003", "50003", "40005"]
EAST_LEFT_LANE = [20001, 30001, 20005, 30005, 20009]  # y = 3996498.25, heading east
EAST_RIGHT_LANE = [20002, 30002, 20006, 30006, 20010]  # y = 3996494.75
WEST_LANE = [20012, 30008, 20008, 30004, 20004]  # westbound, the far lane


def hard_stop_log() -> dict:
    """10 m/s, then 2.5 m/s^2 from just after t = 1.5 s (frame 3 logs no deceleration yet) to a
    standstill 5 m behind a stopped car."""
    # Rear axle stops at 35 + 20 = 55 m; front bumper 4.049 m ahead; car rear 5 m further.
    car_centre = 55.0 + 4.049 + 5.0 + 4.6 / 2
    return {
        "name": "hard_stop",
        "frames": 16,
        "command": "forward",
        "route": STRAIGHT_ROUTE,
        "ego": {"path": EAST_LEFT_LANE, "s0": 20.0, "v0": 10.0, "accel": [[1.505, 0.0], [4.0, -2.5]]},
        "agents": [
            {
                "token": "stopped_car",
                "type": "vehicle",
                "size": [4.6, 1.9, 1.6],
                "path": EAST_LEFT_LANE,
                "s0": car_centre,
                "v0": 0.0,
            },
            {
                "token": "oncoming",
                "type": "vehicle",
                "size": [4.8, 2.0, 1.6],
                "path": WEST_LANE,
                "s0": 40.0,
                "v0": 9.0,
            },
            {
                "token": "cone",
                "type": "traffic_cone",
                "size": [0.4, 0.4, 0.7],
                "pose": [663990.0, 3996492.6, 0.0],
            },
        ],
    }


def hard_stop_cases() -> dict:
    return {
        "description": "Straight road (the sample's log-A region): a hard stop behind a stopped car, "
        "lane changes around it, and comfort edge cases.",
        "log": hard_stop_log(),
        "scored": [
            {
                "frame": 3,
                "plans": {
                    "logged": LOGGED,
                    "uniform_stop_2.5": straight(10.0, -2.5),
                    "stop_4.0": straight(10.0, -4.0),
                    "stop_5.0": straight(10.0, -5.0),
                    "brake_1.5": straight(10.0, -1.5),
                    "constant_velocity": straight(10.0),
                    "accelerate_2.0": straight(10.0, 2.0),
                    "lane_change_right_3s": lane_change(10.0, -3.5, 3.0),
                    "lane_change_right_1s": lane_change(10.0, -3.5, 1.0, 0.5),
                    "swerve_left_2s": lane_change(10.0, 3.5, 2.0),
                    "stand_still": straight(0.0),
                },
            },
            {
                "frame": 5,
                "plans": {
                    "logged": LOGGED,
                    "constant_velocity": straight(7.5),
                    "stop_4.5": straight(7.5, -4.5),
                },
            },
        ],
    }


# Junction region: the signalised 4-way intersection, approach from the south-west arm.
APPROACH_INNER, APPROACH_OUTER = 20013, 20014
LEFT = [APPROACH_INNER, 30009, 20027]
STRAIGHT = [APPROACH_INNER, 30010, 20023]
STRAIGHT_OUTER = [APPROACH_OUTER, 30011, 20024]
RIGHT = [APPROACH_OUTER, 30012, 20020]
CROSS_EAST = [30013, 30014, 30015, 30016]  # from the east arm
CROSS_WEST = [30021, 30022, 30023, 30024]  # from the west arm
OPPOSITE = [30017, 30018, 30019, 30020]  # from the north arm
OURS = [30009, 30010, 30011, 30012]


def lights(red_ours=(), frames: int = 20, ours_red_until: int = -1) -> list:
    """Crossing arms red throughout, ours green (or red up to frame ``ours_red_until``)."""
    out = [{"connector": c, "red": list(range(frames))} for c in CROSS_EAST + CROSS_WEST]
    out += [{"connector": c, "red": list(range(frames))} for c in OPPOSITE]
    out += [{"connector": c, "red": list(range(ours_red_until + 1))} for c in OURS]
    return out


def junction_agents() -> list:
    """Crossing traffic waiting at the red stop lines, and one of each other class."""
    return [
        {
            "token": "east_waiting",
            "type": "vehicle",
            "size": [4.7, 1.9, 1.6],
            "path": [20017],
            "s0": 112.0,
            "v0": 0.0,
        },
        {
            "token": "west_waiting",
            "type": "vehicle",
            "size": [4.7, 1.9, 1.6],
            "path": [20025],
            "s0": 110.0,
            "v0": 0.0,
        },
        {
            "token": "north_waiting",
            "type": "vehicle",
            "size": [4.7, 1.9, 1.6],
            "path": [20022],
            "s0": 112.0,
            "v0": 0.0,
        },
        {
            "token": "leaving_east",
            "type": "vehicle",
            "size": [4.5, 1.9, 1.5],
            "path": [20019],
            "s0": 30.0,
            "v0": 9.0,
        },
        {
            "token": "pedestrian",
            "type": "pedestrian",
            "size": [0.6, 0.6, 1.8],
            "pose": [664625.0, 3997270.0, 1.1],
        },
        {
            "token": "bicycle",
            "type": "bicycle",
            "size": [1.8, 0.6, 1.5],
            "path": [20016],
            "s0": 30.0,
            "v0": 4.0,
            "offset": -1.2,
        },
        {"token": "barrier", "type": "barrier", "size": [2.0, 0.4, 1.0], "pose": [664700.0, 3997250.0, 2.67]},
        {"token": "sign", "type": "czone_sign", "size": [0.5, 0.5, 1.5], "pose": [664607.0, 3997190.0, 1.1]},
        {
            "token": "object",
            "type": "generic_object",
            "size": [1.0, 1.0, 1.0],
            "pose": [664560.0, 3997250.0, 0.0],
        },
    ]


def junction_case(name: str, path: list, route: list, command: str, description: str, **kwargs) -> dict:
    motion = {
        "path": path,
        "s0": kwargs.get("s0", 64.0),
        "v0": kwargs.get("v0", 9.0),
        "accel": kwargs.get("accel", [[3.0, -0.8], [4.0, 0.0], [3.0, 0.8]]),
    }
    frames = kwargs.get("frames", 20)
    agents = junction_agents() + kwargs.get("agents", [])
    scored = [
        {"frame": f, "plans": {"logged": LOGGED, "constant_velocity": straight(kwargs.get("v_plan", 8.0))}}
        for f in kwargs.get("scored", (3, 5, 7, 9))
    ]
    return {
        "description": description,
        "log": {
            "name": name,
            "frames": frames,
            "command": command,
            "route": route,
            "ego": motion,
            "agents": agents,
            "lights": kwargs.get("lights", lights(frames=frames)),
        },
        "scored": scored,
    }


def junction_cases() -> dict[str, dict]:
    lead = {
        "token": "lead",
        "type": "vehicle",
        "size": [4.6, 1.9, 1.6],
        "path": LEFT,
        "s0": 90.0,
        "v0": 7.0,
        "accel": [[10.0, 0.0]],
    }
    queue = [
        {
            "token": f"queue_{k}",
            "type": "vehicle",
            "size": [4.6, 1.9, 1.6],
            "path": STRAIGHT_OUTER,
            "s0": 116.0 - k * 7.0,
            "v0": 0.0,
        }
        for k in range(3)
    ]
    return {
        "junction_left": junction_case(
            "junction_left",
            LEFT,
            ["40007", "50005", "40014"],
            "left",
            "Left turn through the signalised intersection on a green light, behind a lead car, "
            "crossing arms red with traffic waiting.",
            agents=[lead],
        ),
        "junction_right": junction_case(
            "junction_right",
            RIGHT,
            ["40007", "50007", "40010"],
            "right",
            "Right turn through the signalised intersection on a green light.",
        ),
        "junction_straight": junction_case(
            "junction_straight",
            STRAIGHT,
            ["40007", "50006", "40012"],
            "forward",
            "Straight through the signalised intersection on a green light.",
            accel=[[10.0, 0.0]],
            v0=9.0,
            s0=60.0,
        ),
        "junction_light_changes": junction_case(
            "junction_light_changes",
            STRAIGHT,
            ["40007", "50006", "40012"],
            "forward",
            "Our light red until 4.5 s, then green: the ego brakes towards the stop line, then goes.",
            s0=70.0,
            v0=8.0,
            accel=[[4.0, -1.6], [1.0, -0.4], [5.0, 1.5]],
            lights=lights(frames=20, ours_red_until=8),
            scored=(3, 5, 7, 9),
        ),
        "junction_green_soon": junction_case(
            "junction_green_soon",
            STRAIGHT,
            ["40007", "50006", "40012"],
            "forward",
            "Our light red until 8 s, the ego at a steady 8 m/s reaches the stop line just after it "
            "turns green: red at t = 0 of frames 13 and 15, green when the ego gets there.",
            s0=40.0,
            v0=8.0,
            accel=[[12.0, 0.0]],
            frames=26,
            lights=lights(frames=26, ours_red_until=15),
            scored=(13, 15),
        )
        | {
            # Without the filter the logged drive's TLC counts: NAVSIM replays the logged light
            # states at 0.1 s, so the light is green by the time the ego reaches it.
            "human_penalty_filter": False,
        },
        "junction_queue": junction_case(
            "junction_queue",
            STRAIGHT_OUTER,
            ["40007", "50006", "40012"],
            "forward",
            "A queue of three stopped cars at our red light; the ego stops behind it.",
            s0=50.0,
            v0=8.0,
            accel=[[1.5, 0.0], [5.0, -1.6], [4.0, 0.0]],
            agents=queue,
            lights=lights(frames=20, ours_red_until=19),
            scored=(3, 5, 7),
        ),
    }


def main() -> None:
    OUT.mkdir(parents=True, exist_ok=True)
    cases = {"v1_hard_stop": hard_stop_cases(), **junction_cases()}
    for name, case in cases.items():
        path = OUT / f"{name}.json"
        if path.exists():
            old = json.loads(path.read_text())
            same = all(old.get(k) == case.get(k) for k in ("log", "scored", "human_penalty_filter"))
            if same:
                case["official"] = old.get("official", {})
        path.write_text(json.dumps(case, indent=1) + "\n")
        print(path.relative_to(REPO))


if __name__ == "__main__":
    main()
