"""The NAVSIM bridge: an agent NAVSIM's own evaluator can run, and its submission file.

With the NAVSIM devkit installed (``pip install read_vla[navsim-devkit]`` plus NAVSIM itself,
see its README), ``ReadVLAAgent`` is a NAVSIM ``AbstractAgent``: NAVSIM's ``run_pdm_score``
and ``run_create_submission_pickle`` run it like any of their agents::

    python navsim/planning/script/run_pdm_score.py agent=read_vla \\
        agent._target_=read_vla.integrations.navsim.ReadVLAAgent \\
        +agent.checkpoint=outputs/read-vla/model ...

The interface follows ``navsim/agents/abstract_agent.py`` (``name``, ``get_sensor_config``,
``initialize``, ``compute_trajectory``) and ``navsim/common/dataclasses.py`` (``AgentInput``:
``ego_statuses[-1]`` holds ``ego_velocity``, ``ego_acceleration`` and the one-hot
``driving_command`` in the order left, forward, right, unknown; ``cameras[-1].cam_f0.image``
the current front image; ``Trajectory(poses (8, 3) float32, TrajectorySampling(4 s, 0.5 s))``)
of autonomousvision/navsim. NAVSIM is imported only when ``ReadVLAAgent`` is first used.

The submission file it writes for NAVSIM is ``read_vla.eval.submission``'s (read safely,
written without NAVSIM installed); its names are importable from here as well.
"""

from __future__ import annotations

import numpy as np

from read_vla.conventions import COMMANDS, NUM_POSES, POSE_DT
from read_vla.eval.submission import (  # noqa: F401  (the submission file's names, kept importable here)
    METADATA_KEYS,
    PREDICTION_KEYS,
    SAMPLING_CLASS,
    SUBMISSION_SUFFIXES,
    TRAJECTORY_CLASS,
    SamplingRecord,
    Submission,
    SubmissionError,
    TrajectoryRecord,
    check_poses,
    read_submission,
    write_submission,
)


# ---------------------------------------------------------------------------- conversions
def command_from_one_hot(one_hot) -> str:
    """Our command string from NAVSIM's one-hot ``driving_command`` (left, forward, right, unknown).

    An all-zero vector means ``unknown``; anything but a length-4 vector is refused.
    """
    values = np.asarray(one_hot, dtype=np.float64).reshape(-1)
    if values.shape != (len(COMMANDS),) or not np.isfinite(values).all():
        raise ValueError(
            f"driving_command must be a one-hot vector of {len(COMMANDS)} numbers, got {one_hot!r}"
        )
    if not values.any():
        return "unknown"
    return COMMANDS[int(values.argmax())]


# ---------------------------------------------------------------------------- the agent
def planner_inputs(agent_input) -> dict:
    """What ``Planner.plan`` needs from a NAVSIM ``AgentInput`` (current frame: the last one).

    Returns:
        ``{"image": (H, W, 3) uint8, "command": str, "velocity": (2,), "acceleration": (2,)}``.
    """
    if not agent_input.ego_statuses:
        raise ValueError("agent_input has no ego status")
    status = agent_input.ego_statuses[-1]
    cameras = agent_input.cameras[-1] if agent_input.cameras else None
    image = getattr(getattr(cameras, "cam_f0", None), "image", None)
    if image is None:
        raise ValueError(
            "agent_input has no front camera image for the current frame; the agent's sensor config "
            "must ask for cam_f0"
        )
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[-1] not in (3, 4):
        raise ValueError(f"the front camera image must be (H, W, 3), got shape {image.shape}")
    return {
        "image": image[..., :3].astype(np.uint8, copy=False),
        "command": command_from_one_hot(status.driving_command),
        "velocity": np.asarray(status.ego_velocity, dtype=np.float64).reshape(2),
        "acceleration": np.asarray(status.ego_acceleration, dtype=np.float64).reshape(2),
    }


_AGENT_CLASS = None


def _agent_class():
    """Build ``ReadVLAAgent`` on NAVSIM's ``AbstractAgent`` (imports NAVSIM and nuPlan)."""
    global _AGENT_CLASS
    if _AGENT_CLASS is not None:
        return _AGENT_CLASS
    try:
        from navsim.agents.abstract_agent import AbstractAgent
        from navsim.common.dataclasses import SensorConfig, Trajectory
        from nuplan.planning.simulation.trajectory.trajectory_sampling import TrajectorySampling
    except ImportError as error:
        raise ImportError(
            "ReadVLAAgent needs the NAVSIM devkit (navsim and nuplan-devkit); install NAVSIM as its README "
            f"says, then `pip install read_vla[navsim-devkit]` ({error})"
        ) from error
    import inspect

    class ReadVLAAgent(AbstractAgent):
        """A READ VLA planner as a NAVSIM agent: front camera + ego status in, 4 s at 0.5 s out.

        Args:
            checkpoint: planner checkpoint directory (``read-vla infer --model``).
            device: torch device (e.g. ``"cuda"``).
            refine: refine plans on the learned field when their mean risk exceeds ``rho``.
            base_model_name_or_path: where the base model of an adapter checkpoint lives.
            trajectory_sampling: must be NAVSIM's default, 8 poses at 0.5 s.
        """

        requires_scene = False

        def __init__(
            self,
            checkpoint: str,
            device: str = "cpu",
            refine: bool = False,
            base_model_name_or_path: str | None = None,
            trajectory_sampling=None,
        ):
            sampling = trajectory_sampling or TrajectorySampling(num_poses=NUM_POSES, interval_length=POSE_DT)
            if sampling.num_poses != NUM_POSES or not np.isclose(sampling.interval_length, POSE_DT):
                raise ValueError(
                    f"ReadVLAAgent plans {NUM_POSES} poses at {POSE_DT} s; got trajectory_sampling "
                    f"{sampling.num_poses} poses at {sampling.interval_length} s"
                )
            # NAVSIM v2's AbstractAgent takes the sampling; v1's takes only requires_scene.
            if "trajectory_sampling" in inspect.signature(AbstractAgent.__init__).parameters:
                super().__init__(trajectory_sampling=sampling, requires_scene=False)
            else:
                super().__init__()
            self._trajectory_sampling = sampling
            self._checkpoint = str(checkpoint)
            self._device = device
            self._refine = bool(refine)
            self._base = base_model_name_or_path
            self._planner = None

        def name(self) -> str:
            return self.__class__.__name__

        def get_sensor_config(self):
            # Only the front camera (ego status always comes with the AgentInput).
            return SensorConfig(
                cam_f0=True,
                cam_l0=False,
                cam_l1=False,
                cam_l2=False,
                cam_r0=False,
                cam_r1=False,
                cam_r2=False,
                cam_b0=False,
                lidar_pc=False,
            )

        def initialize(self) -> None:
            from read_vla.planner import Planner

            self._planner = Planner.from_pretrained(
                self._checkpoint, device=self._device, base_model_name_or_path=self._base
            )

        def compute_trajectory(self, agent_input):
            if self._planner is None:
                self.initialize()
            inputs = planner_inputs(agent_input)
            plan = self._planner.plan(**inputs, refine=self._refine)
            poses = check_poses(plan.trajectory.numpy(), "planned trajectory")
            return Trajectory(poses, self._trajectory_sampling)

    _AGENT_CLASS = ReadVLAAgent
    return ReadVLAAgent


def __getattr__(name: str):
    # ``ReadVLAAgent`` is built on first access, so importing this module never needs NAVSIM
    # (and Hydra's ``_target_: read_vla.integrations.navsim.ReadVLAAgent`` still finds it).
    if name == "ReadVLAAgent":
        return _agent_class()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
