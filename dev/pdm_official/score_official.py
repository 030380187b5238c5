"""Score the PDM cases of ``tests/eval/pdm/official/*.json`` with the official navsim code.

Runs only where navsim and nuplan-devkit are installed (never in CI, never our
dependency): navsim v2.2 gives ``official.v2``, navsim v1.1 gives ``official.v1``; the
script finds which one it runs under. For every case file it writes the case's log (through
``official_logs.py``, the same writer the tests use) into a temporary OPENSCENE root beside
a copy of the NAVSIM sample's maps, loads each scored frame with navsim's ``SceneLoader``,
builds its metric cache with navsim's ``MetricCacheProcessor`` (PDM-Closed on the real map,
interpolated agents and lights) and scores every plan with navsim's ``pdm_score``
(non-reactive log replay for v2, the human-penalty filter on, as the defaults). Values are
stored rounded to 6 decimals, beside the PDM-Closed raw progress. For v2 the logged plan also
gets EC against the logged plan of the frame 0.5 s earlier (as ``run_pdm_score_one_stage.py``
pairs adjacent frames) and the final score with it; other plans are scored without EC.

    /work/venv-navsim2/bin/python dev/pdm_official/score_official.py --sample /work/shared/navsim_sample
    /work/venv-navsim1/bin/python dev/pdm_official/score_official.py --sample /work/shared/navsim_sample

The environments (Python 3.11; the devkits' full requirements pin packages that do not
install there, so only what the scorer path imports):

    python -m venv VENV
    VENV/bin/pip install -r dev/pdm_official/requirements.txt   # + pytorch-lightning for v2.2
    VENV/bin/pip install --no-deps -e NUPLAN_DEVKIT             # tag nuplan-devkit-v1.2
    VENV/bin/pip install --no-deps -e NAVSIM                    # tag v2.2 or v1.1
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
CASES = REPO / "tests" / "eval" / "pdm" / "official"
sys.path.insert(0, str(REPO / "tests" / "eval" / "pdm"))

import official_logs  # noqa: E402

MAP_VERSION = "nuplan-maps-v1.0"
FIRST_SCENE_FRAME = 3  # a scene needs 3 history frames before its current one


def navsim_version() -> str:
    try:
        import navsim.traffic_agents_policies  # noqa: F401  (v2 only)
    except ImportError:
        return "v1"
    return "v2"


def _round(value):
    return None if value is None or not np.isfinite(value) else round(float(value), 6)


def _scene_loader(version: str, root: Path, log_name: str):
    from navsim.common.dataclasses import SceneFilter
    from navsim.common.dataloader import SceneLoader

    scene_filter = SceneFilter(
        num_history_frames=4, num_future_frames=10, frame_interval=1, has_route=True, log_names=[log_name]
    )
    data = root / "navsim_logs" / "mini"
    blobs = root / "sensor_blobs" / "mini"
    if version == "v2":
        return SceneLoader(data_path=data, original_sensor_path=blobs, scene_filter=scene_filter)
    return SceneLoader(data_path=data, sensor_blobs_path=blobs, scene_filter=scene_filter)


def _metric_cache_v1(scenario):
    from navsim.planning.metric_caching.metric_cache import MetricCache
    from navsim.planning.metric_caching.metric_cache_processor import MetricCacheProcessor

    processor = MetricCacheProcessor(cache_path=None, force_feature_computation=True)
    planner_input, initialization = processor._get_planner_inputs(scenario)
    processor._pdm_closed.initialize(initialization)
    trajectory = processor._pdm_closed.compute_planner_trajectory(planner_input)
    observation = processor._interpolate_gt_observation(scenario)
    return MetricCache(
        Path("unused"),
        trajectory,
        scenario.initial_ego_state,
        observation,
        processor._pdm_closed._centerline,
        list(processor._pdm_closed._route_lane_dict.keys()),
        processor._pdm_closed._drivable_area_map,
    )


def _metric_cache_v2(scenario):
    from navsim.planning.metric_caching.metric_cache_processor import MetricCacheProcessor
    from nuplan.planning.simulation.trajectory.trajectory_sampling import TrajectorySampling

    processor = MetricCacheProcessor(
        cache_path=None,
        force_feature_computation=True,
        proposal_sampling=TrajectorySampling(num_poses=40, interval_length=0.1),
    )
    return processor.compute_metric_cache(scenario)


def _pdm_closed_progress(metric_cache, simulator, scorer_factory, version):
    """PDM-Closed's raw progress as the scorer measures it (its trajectory simulated alone)."""
    from navsim.evaluate.pdm_score import get_trajectory_as_array

    state = metric_cache.ego_state
    states = get_trajectory_as_array(metric_cache.trajectory, simulator.proposal_sampling, state.time_point)
    simulated = simulator.simulate_proposals(states[None], state)
    scorer = scorer_factory()
    cache = copy.deepcopy(metric_cache)
    if version == "v2":
        scorer.score_proposals(
            simulated,
            cache.observation,
            cache.centerline,
            cache.route_lane_ids,
            cache.drivable_area_map,
            cache.map_parameters,
            cache.observation.detections_tracks[: simulated.shape[1]],
        )
    else:
        scorer.score_proposals(
            simulated, cache.observation, cache.centerline, cache.route_lane_ids, cache.drivable_area_map
        )
    return float(scorer._progress_raw[0])


def _logged_states(loader, frames, index, root, sampling, simulator):
    """Simulated states of the logged plan scored at frame ``index`` (non-reactive, v2)."""
    from navsim.common.dataclasses import Trajectory
    from navsim.evaluate.pdm_score import pdm_score
    from navsim.planning.scenario_builder.navsim_scenario import NavSimScenario
    from navsim.planning.simulation.planner.pdm_planner.scoring.pdm_scorer import PDMScorer, PDMScorerConfig
    from navsim.traffic_agents_policies.log_replay_traffic_agents import LogReplayTrafficAgents
    from nuplan.planning.simulation.trajectory.trajectory_sampling import TrajectorySampling

    scene = loader.get_scene_from_token(frames[index]["token"])
    cache = _metric_cache_v2(NavSimScenario(scene, str(root / "maps"), MAP_VERSION))
    poses = official_logs.plan_poses(frames, index, {"logged": True})
    trajectory = Trajectory(poses.astype(np.float32), TrajectorySampling(num_poses=8, interval_length=0.5))
    scorer = PDMScorer(sampling, PDMScorerConfig(human_penalty_filter=True))
    _, states = pdm_score(cache, trajectory, sampling, simulator, scorer, LogReplayTrafficAgents(sampling))
    return states


def _two_frame_comfort(current: np.ndarray, previous: np.ndarray) -> float:
    """scene_aggregator.py ``_compute_two_frame_comfort`` for frames 0.5 s apart."""
    from navsim.planning.simulation.planner.pdm_planner.scoring.pdm_comfort_metrics import (
        ego_is_two_frame_extended_comfort,
    )

    overlap = 5  # round(0.5 s / 0.1 s)
    current, previous = current[:-overlap], previous[overlap:]
    times = np.arange(len(current)) * 0.1
    return float(ego_is_two_frame_extended_comfort(current[None], previous[None], times)[0])


def score_case_file(path: Path, sample: Path, version: str, workdir: Path) -> None:
    from navsim.common.dataclasses import Trajectory
    from navsim.evaluate.pdm_score import pdm_score
    from navsim.planning.scenario_builder.navsim_scenario import NavSimScenario
    from navsim.planning.simulation.planner.pdm_planner.scoring.pdm_scorer import PDMScorer, PDMScorerConfig
    from navsim.planning.simulation.planner.pdm_planner.simulation.pdm_simulator import PDMSimulator
    from nuplan.planning.simulation.trajectory.trajectory_sampling import TrajectorySampling

    case = json.loads(path.read_text())
    sampling = TrajectorySampling(num_poses=40, interval_length=0.1)
    simulator = PDMSimulator(sampling)

    # v2: default_scoring's pdm_scorer.yaml turns the human-penalty filter on (a case may turn
    # it off); v1.1 has none.
    human_filter = bool(case.get("human_penalty_filter", True))

    def scorer_factory():
        return PDMScorer(
            sampling,
            PDMScorerConfig(human_penalty_filter=human_filter) if version == "v2" else PDMScorerConfig(),
        )

    root = workdir
    log_path = official_logs.write_log(case["log"], sample, root)
    frames = official_logs.log_frames(case["log"], sample)
    loader = _scene_loader(version, root, log_path.stem)
    results = {}
    for scored in case["scored"]:
        index = int(scored["frame"])
        token = frames[index]["token"]
        scene = loader.get_scene_from_token(token)
        scenario = NavSimScenario(scene, str(root / "maps"), MAP_VERSION)
        metric_cache = _metric_cache_v2(scenario) if version == "v2" else _metric_cache_v1(scenario)
        frame_out = {
            "pdm_closed_raw_progress": _round(
                _pdm_closed_progress(metric_cache, simulator, scorer_factory, version)
            ),
            "plans": {},
        }
        for name, plan in scored["plans"].items():
            poses = official_logs.plan_poses(frames, index, plan)
            trajectory = Trajectory(
                poses.astype(np.float32), TrajectorySampling(num_poses=8, interval_length=0.5)
            )
            cache = copy.deepcopy(metric_cache)  # scoring updates the cache's observation in place
            scorer = scorer_factory()
            if version == "v2":
                from navsim.planning.script.run_pdm_score_one_stage import compute_final_scores
                from navsim.traffic_agents_policies.log_replay_traffic_agents import (
                    LogReplayTrafficAgents,
                )

                row, states = pdm_score(
                    cache, trajectory, sampling, simulator, scorer, LogReplayTrafficAgents(sampling)
                )
                row = row.copy()
                row["two_frame_extended_comfort"] = np.nan
                if name == "logged" and index - 1 >= FIRST_SCENE_FRAME:
                    # EC as run_pdm_score_one_stage.py gets it: the logged plan of the frame 0.5 s
                    # earlier, both simulated, compared by scene_aggregator.py's rule.
                    row["two_frame_extended_comfort"] = _two_frame_comfort(
                        states, _logged_states(loader, frames, index - 1, root, sampling, simulator)
                    )
                final = compute_final_scores(row).iloc[0]
                keys = (
                    "no_at_fault_collisions",
                    "drivable_area_compliance",
                    "driving_direction_compliance",
                    "traffic_light_compliance",
                    "ego_progress",
                    "time_to_collision_within_bound",
                    "lane_keeping",
                    "history_comfort",
                    "two_frame_extended_comfort",
                    "score",
                )
                values = {k: _round(final[k]) for k in keys}
                if values["two_frame_extended_comfort"] is None:
                    del values["two_frame_extended_comfort"]
            else:
                from dataclasses import asdict

                result = asdict(pdm_score(cache, trajectory, sampling, simulator, scorer))
                keys = (
                    "no_at_fault_collisions",
                    "drivable_area_compliance",
                    "ego_progress",
                    "time_to_collision_within_bound",
                    "comfort",
                    "score",
                )
                values = {k: _round(result[k]) for k in keys}
            if version == "v1":  # v2's human-penalty filter scores the human last with this scorer
                values["raw_progress"] = _round(scorer._progress_raw[1])
            frame_out["plans"][name] = values
        results[str(index)] = frame_out
    case.setdefault("official", {})[version] = results
    path.write_text(json.dumps(case, indent=1) + "\n")
    print(f"{path.name}: {version} scored {len(results)} frame(s)")


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sample", type=Path, required=True, help="the NAVSIM sample (maps, template log)")
    parser.add_argument("cases", nargs="*", type=Path, help="case files (default: every one)")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        workdir = Path(tmp)
        shutil.copytree(args.sample / "maps", workdir / "maps")  # the devkit writes .maplocks/ there
        (workdir / "sensor_blobs").mkdir()
        (workdir / "sensor_blobs" / "mini").symlink_to((args.sample / "sensor_blobs" / "mini").resolve())
        # navsim reads these when its modules are imported.
        os.environ["NUPLAN_MAPS_ROOT"] = str(workdir / "maps")
        os.environ["OPENSCENE_DATA_ROOT"] = str(workdir)
        os.environ.setdefault("NUPLAN_MAP_VERSION", MAP_VERSION)
        version = navsim_version()
        for path in args.cases or sorted(CASES.glob("*.json")):
            score_case_file(path, args.sample, version, workdir)


if __name__ == "__main__":
    main()
