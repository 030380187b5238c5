"""NAVSIM's PDM score (v1 PDMS, v2 EPDMS) on our scene rows, without nuPlan or NAVSIM.

Modules: ``simulation`` (interpolation to 0.1 s, batch LQR tracker, kinematic bicycle),
``scene`` (map layers and agents at 0.1 s), ``planner`` (PDM-Closed), ``metrics`` (every
sub-score), ``score`` (aggregation, ``score_scene``, ``score_dataset``), ``config`` (every
constant with the official file it comes from).

Deviations from the official scorer (navsim v2.2 line; v1 rules from the v1.1 tag), measured
against both on the cases of ``tests/eval/pdm/official/`` (``dev/pdm_official/``):

- Agents are non-reactive (NAVSIM's default ``LogReplayTrafficAgents``); the reactive IDM
  traffic policy is not ported.
- No map API: the map is the row's polygons. Drivable area = ``drivable_area`` (the data
  builder decides what counts: NAVSIM counts roadblocks, intersections, car parks); lanes and
  lane connectors = ``lanes`` with ``on_route``; red lights = ``red_lights`` with
  ``red_light_states`` (the builder keeps the route's red connectors and their logged state at
  every 0.5 s slice, each held for the 0.1 s steps up to the next, as NAVSIM's metric cache
  does; rows without states keep their lights red throughout); the route centreline is
  ``route`` as given (NAVSIM searches the lane graph from the starting lane with Dijkstra);
  without a route the expert's poses extended 100 m straight stand in. PDM-Closed's speed
  limit is that of the on-route lane under the rear axle (``speed_limit`` 0 = unknown ->
  15 m/s fallback); PDM-Closed stops for any zone red at t = 0 that its corridor meets
  (NAVSIM gives it only the current frame's lights), except one the ego already lies within.
- Agents have no track ids across scenes; a track's velocity when first seen is the row's
  t = 0 velocity, or the slice-to-slice velocity for tracks appearing later; box sizes are
  those of the first slice seen.
- v1's TTC looks up to 4.9 s: beyond 4 s a track present at 4 s moves on at its last velocity
  (NAVSIM's v1 cache logged 5 s). Tracks overlapping the ego at t = 0 are dropped in v2
  (its log-replay rule) and kept in v1, as NAVSIM does.
- History comfort: the schema keeps only the ego's poses at -1.5, -1, -0.5 s; the 14 history
  states (-1.5 .. -0.2 s, joined to the simulation as if 0.1 s apart, as NAVSIM does) are
  interpolated from them and carry the current velocity and acceleration (NAVSIM uses the
  logged ones) with zero yaw rate (as NAVSIM's history ego states). NAVSIM gets 15 states
  when the logged history spans a little over 1.5 s (timestamp jitter); we always take 14.
- Scenes without drivable-area polygons are not judged: every value is NaN.
- The human-penalty filter applies to v1 as well when asked (NAVSIM v1 had none): pass
  ``human_penalty_filter=False`` for NAVSIM v1's numbers.
- Collision and TTC overlap tests use the separating-axis theorem on the boxes (touching
  counts, as shapely's ``intersects``); map tests use shapely's strict ``contains``.

Kept as NAVSIM has it: v1 is the v1.1 tag's (comfort with rear-axle accelerations and
whole-horizon windows, EP masked by NC * DAC, no DDC or TLC in the product); the tracker's
velocity fit uses NAVSIM's regulariser as built (``simulation._penalty_rows``).
"""

from .score import (
    PDM_COLUMNS,
    V1_KEYS,
    V2_KEYS,
    PreparedScene,
    ScoreTable,
    evaluate_states,
    finalise,
    score_dataset,
    score_group,
    score_keys,
    score_scene,
)
from .simulation import initial_state, plan_to_reference, simulate, simulate_plans

__all__ = [
    "PDM_COLUMNS",
    "PreparedScene",
    "ScoreTable",
    "V1_KEYS",
    "V2_KEYS",
    "evaluate_states",
    "finalise",
    "initial_state",
    "plan_to_reference",
    "score_dataset",
    "score_group",
    "score_keys",
    "score_scene",
    "simulate",
    "simulate_plans",
]
