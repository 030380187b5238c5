"""Planning from a camera image and a navigation command: ``Planner`` and its ``Plan``.

A ``Planner`` joins a trained ``ReadVLAForPlanning``, the project's collator (the same
prompt and image sizing as in training) and, on request, the post-hoc refinement of
Sec. 3.4 on the learned field::

    planner = Planner.from_pretrained("outputs/read-vla")
    plan = planner.plan("front.jpg", "turn left", velocity=5.2, acceleration=0.3)
    plan.trajectory        # (8, 3) poses (x, y, heading) at t = 0.5 ... 4 s, ego frame
    plan.field.query(...)  # the scene's continuous risk field

One forward pass of the backbone serves a whole batch; nothing is generated as text.

The chosen trajectory is made physical before it is returned (``settle_trajectory``): a
plan that slows down stops instead of creeping backwards, and a pose that barely moves
keeps the heading of the pose before it (a heading follows motion only when there is
motion). ``Plan.proposals[Plan.best_index]`` keeps the model's own poses.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch

from read_vla.conventions import POSE_DT, check_ego_state
from read_vla.field import GaussianRiskField
from read_vla.model import ReadVLAForPlanning


@dataclass
class Plan:
    """The plan for one scene (``M`` proposals of ``K`` poses, ego frame, NAVSIM conventions).

    Attributes:
        trajectory: ``(K, 3)`` the chosen poses ``(x, y, heading)``: the best-scored proposal,
            refined when refinement moved it.
        proposals: ``(M, K, 3)`` every proposal as the model predicted it.
        scores: ``(M,)`` proposal probabilities (softmax of the score logits).
        best_index: index of the best-scored proposal.
        field: the scene's ``GaussianRiskField`` (batch of one), queryable anywhere.
        risk: ``(K,)`` the field at pose ``k`` of ``trajectory``, slice ``k``.
        refined: whether refinement ran on the trajectory (asked for, and its mean risk
            was above the threshold ``rho``).
        initial_trajectory: ``(K, 3)`` the best-scored proposal before refinement (settled).
        times: ``(K,)`` seconds of the poses.
        command, velocity, acceleration, instruction: the inputs, as understood.
    """

    trajectory: torch.Tensor
    proposals: torch.Tensor
    scores: torch.Tensor
    best_index: int
    field: GaussianRiskField
    risk: torch.Tensor
    refined: bool
    initial_trajectory: torch.Tensor
    times: torch.Tensor
    command: str
    velocity: tuple[float, float]
    acceleration: tuple[float, float]
    instruction: str | None = None

    @property
    def mean_risk(self) -> float:
        """Mean of ``risk`` over the poses (the quantity refinement lowers)."""
        return float(self.risk.mean())

    def to_dict(self) -> dict:
        """A JSON-ready summary (lists of floats; the field itself is left out)."""
        return {
            "command": self.command,
            "velocity": list(self.velocity),
            "acceleration": list(self.acceleration),
            "instruction": self.instruction,
            "times": self.times.tolist(),
            "trajectory": self.trajectory.tolist(),
            "risk": self.risk.tolist(),
            "mean_risk": self.mean_risk,
            "refined": self.refined,
            "initial_trajectory": self.initial_trajectory.tolist(),
            "best_index": self.best_index,
            "scores": self.scores.tolist(),
            "proposals": self.proposals.tolist(),
        }


STANDSTILL_SPEED = 0.5  # m/s: slower steps give no direction of motion (pose noise, a stopping car)


def settle_trajectory(
    trajectory: torch.Tensor,
    standstill_speed: float = STANDSTILL_SPEED,
    allow_reverse: bool = False,
    dt: float = POSE_DT,
) -> torch.Tensor:
    """``(..., K, 3)`` poses made physical: no backward creep, no turning on the spot.

    Walking from the ego origin (heading 0), a step that goes backwards along the heading
    of the pose it starts from is replaced by standing still (unless ``allow_reverse``), and
    a step slower than ``standstill_speed`` keeps the previous heading. Steps faster than
    that, forwards, are returned as they are.
    """
    poses = trajectory.detach().clone()
    flat = poses.reshape(-1, poses.shape[-2], 3)
    for row in flat:
        x, y, heading = 0.0, 0.0, 0.0
        for k in range(row.shape[0]):
            dx, dy = float(row[k, 0]) - x, float(row[k, 1]) - y
            along = dx * math.cos(heading) + dy * math.sin(heading)
            if along < 0.0 and not allow_reverse:
                row[k, 0], row[k, 1] = x, y  # stop rather than drive backwards
                dx = dy = 0.0
            if math.hypot(dx, dy) < standstill_speed * dt:
                row[k, 2] = heading  # no motion, no new direction
            x, y, heading = float(row[k, 0]), float(row[k, 1]), float(row[k, 2])
    return poses


def check_device(device) -> torch.device:
    """``device`` as a ``torch.device`` that exists on this machine.

    Raises:
        ValueError: for a malformed name, or an accelerator this machine does not have.
    """
    try:
        device = torch.device(device)
    except (RuntimeError, TypeError) as error:
        raise ValueError(
            f"device {device!r} is not a torch device ({error}); use cpu, cuda or cuda:N"
        ) from None
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(
                f"device {str(device)!r}: this machine has no usable CUDA GPU (torch.cuda.is_available() is "
                "False); use --device cpu"
            )
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise ValueError(
                f"device {str(device)!r}: this machine has {torch.cuda.device_count()} CUDA GPU(s); "
                "use cuda:0 .. cuda:N-1"
            )
    if device.type == "mps" and not torch.backends.mps.is_available():
        raise ValueError(f"device {str(device)!r}: MPS is not available on this machine; use --device cpu")
    return device


class Planner:
    """Plan trajectories (and their risk fields) with a trained READ VLA planner.

    Args:
        model: a ``ReadVLAForPlanning`` (put in eval mode here).
        processor: the processor whose tokenizer knows the placeholders; default the one
            loaded with the model.
        refine_config: ``read_vla.refine.RefineConfig`` for ``refine=True``; default its defaults.
        min_pixels, max_pixels: image budget of the collator; ``None`` keeps the processor's
            own, as training does unless told otherwise.
        standstill_speed: m/s below which a step keeps the previous heading (``settle_trajectory``).
        allow_reverse: keep backward steps instead of stopping (a planner trained to reverse).
    """

    def __init__(
        self,
        model: ReadVLAForPlanning,
        processor=None,
        refine_config=None,
        min_pixels: int | None = None,
        max_pixels: int | None = None,
        standstill_speed: float = STANDSTILL_SPEED,
        allow_reverse: bool = False,
    ) -> None:
        from read_vla.data.collator import ReadVLACollator

        processor = processor if processor is not None else model.processor
        if processor is None:
            raise ValueError(
                "the model has no processor; load it with Planner.from_pretrained(directory) or pass processor="
            )
        self.model = model.eval()
        self.processor = processor
        self.refine_config = refine_config
        if not (math.isfinite(standstill_speed) and standstill_speed >= 0):
            raise ValueError(f"standstill_speed must be a finite speed >= 0 in m/s, got {standstill_speed!r}")
        self.standstill_speed = float(standstill_speed)
        self.allow_reverse = bool(allow_reverse)
        config = model.config
        # Left padding puts the last trajectory query at the end of every row.
        self.collator = ReadVLACollator(
            processor,
            config.num_risk_tokens,
            config.num_queries,
            grid=config.grid,
            min_pixels=min_pixels,
            max_pixels=max_pixels,
            padding_side="left",
            with_targets=False,
        )

    @classmethod
    def from_pretrained(
        cls,
        pretrained_model_name_or_path,
        *,
        device=None,
        base_model_name_or_path=None,
        trust_remote_code: bool = False,
        refine_config=None,
        min_pixels: int | None = None,
        max_pixels: int | None = None,
        revision: str | None = None,
        token: str | bool | None = None,
        cache_dir=None,
        local_files_only: bool = False,
    ) -> Planner:
        """Load a planner checkpoint (``ReadVLAForPlanning.save_pretrained`` or ``save_merged``).

        Args:
            pretrained_model_name_or_path: the checkpoint folder, or a Hub model repo id.
            device: where to run (e.g. ``"cuda"``); default CPU. A device this machine does
                not have is a ``ValueError``, before anything is loaded.
            base_model_name_or_path: where the base model of an adapter checkpoint lives.
            trust_remote_code: passed to transformers; Qwen3-VL never needs it.
            refine_config, min_pixels, max_pixels: as for ``Planner``.
            revision, token, cache_dir, local_files_only: for a repo id, as for
                ``huggingface_hub.snapshot_download``.
        """
        device = None if device is None else check_device(device)
        model = ReadVLAForPlanning.from_pretrained(
            pretrained_model_name_or_path,
            base_model_name_or_path=base_model_name_or_path,
            trust_remote_code=trust_remote_code,
            revision=revision,
            token=token,
            cache_dir=cache_dir,
            local_files_only=local_files_only,
        )
        if device is not None:
            model = model.to(device)
        return cls(model, refine_config=refine_config, min_pixels=min_pixels, max_pixels=max_pixels)

    @property
    def device(self) -> torch.device:
        return next(self.model.parameters()).device

    # ------------------------------------------------------------------ planning
    def plan(
        self,
        image,
        command: str,
        velocity,
        acceleration=0.0,
        instruction: str | None = None,
        refine: bool = False,
    ) -> Plan:
        """Plan one scene.

        Args:
            image: a PIL image, an image file path, or an ``(H, W, 3)`` uint8 array.
            command: ``turn left``, ``go straight``, ``turn right`` or ``unknown`` (synonyms
                such as ``left`` are accepted).
            velocity: forward speed in m/s, or ``(vx, vy)`` in the ego frame.
            acceleration: forward acceleration in m/s^2, or ``(ax, ay)``.
            instruction: optional free text appended to the prompt.
            refine: refine the chosen trajectory on the learned field when its mean risk
                exceeds the refinement threshold ``rho``.

        Returns:
            The ``Plan``.
        """
        return self.plan_batch([image], [command], [velocity], [acceleration], [instruction], refine=refine)[
            0
        ]

    def plan_batch(
        self,
        images: Sequence,
        commands: Sequence[str],
        velocities: Sequence,
        accelerations: Sequence | None = None,
        instructions: Sequence[str | None] | None = None,
        refine: bool = False,
    ) -> list[Plan]:
        """Plan many scenes with one forward pass (arguments as in ``plan``, one per scene)."""
        n = len(images)
        accelerations = [0.0] * n if accelerations is None else list(accelerations)
        instructions = [None] * n if instructions is None else list(instructions)
        for name, values in (("commands", commands), ("velocities", velocities)):
            if len(values) != n:
                raise ValueError(f"{name} has {len(values)} entries for {n} images")
        for name, values in (("accelerations", accelerations), ("instructions", instructions)):
            if len(values) != n:
                raise ValueError(f"{name} has {len(values)} entries for {n} images")
        if n == 0:
            return []
        # The collator checks the command and the ego state (read_vla.data.collator.row_inputs).
        rows = [
            {
                "image": images[index],
                "command": commands[index],
                "ego_velocity": velocities[index],
                "ego_acceleration": accelerations[index],
                "instruction": instructions[index],
            }
            for index in range(n)
        ]
        batch, understood = self.collator.collate(rows)
        for index, inputs in enumerate(understood):
            where = "the scene" if n == 1 else f"scene {index}"
            check_ego_state(inputs.velocity, inputs.acceleration, where)
        device = self.device
        batch = {key: value.to(device) for key, value in batch.items()}
        # no_grad rather than inference_mode: the plans' fields stay usable in autograd
        # (refinement, or a user's own optimisation through field.query).
        with torch.no_grad():
            output = self.model(**batch)
        field_all = self.model.risk_field(output)  # output.field, the decoder's own
        predicted = output.trajectory.float()  # (B, K, 3)
        chosen = self._settle(predicted)
        refined = torch.zeros(n, dtype=torch.bool, device=device)
        final = chosen
        if refine:
            from read_vla.refine import RefineConfig, refine_trajectories

            result = refine_trajectories(chosen, field_all, self.refine_config or RefineConfig())
            final = self._settle(result.trajectories.to(chosen))
            refined = result.refined.to(device)
        with torch.no_grad():
            risk = field_all.query_trajectory(final)  # (B, K)
        probabilities = output.scores.float().softmax(dim=-1)
        times = torch.tensor(self.model.config.pose_times)
        plans = []
        for b, row in enumerate(rows):
            plans.append(
                Plan(
                    trajectory=final[b].cpu(),
                    proposals=output.proposals[b].float().cpu(),
                    scores=probabilities[b].cpu(),
                    best_index=int(output.best_index[b]),
                    field=field_all[b],
                    risk=risk[b].float().cpu(),
                    refined=bool(refined[b]),
                    initial_trajectory=chosen[b].cpu(),
                    times=times.clone(),
                    command=understood[b].command,
                    velocity=understood[b].velocity,
                    acceleration=understood[b].acceleration,
                    instruction=row["instruction"],
                )
            )
        return plans

    def _settle(self, trajectories: torch.Tensor) -> torch.Tensor:
        return settle_trajectory(trajectories, self.standstill_speed, self.allow_reverse).to(trajectories)
