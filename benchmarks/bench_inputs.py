"""Does a trained planner read its inputs? Image, command and field checks beside their baselines.

For an exported planner (``outputs/tiny/model``) and a scene dataset it prints, each beside
a named baseline measured in the same run, as a ratio:

- ADE with each scene's own image against another scene's image (same ego state and command);
- the final-pose gap between "turn left" and "turn right" on turning scenes (a command-blind
  planner: 0 m), and the turning scenes' ADE against constant velocity's;
- command following on counterfactual groups against a command-blind planner's share;
- the field's AUROC (non-drivable and agent cells) against the scene-blind reference (each
  cell's mask frequency over the same scenes), and its across-scene spread.

Usage::

    .venv/bin/python benchmarks/bench_inputs.py --model outputs/tiny/model \\
        --data outputs/data/synthetic_tiny_v2 --split test --scenes 200

The recipe computes the same figures at the end of training (``eval_results.json``); this
script reruns them on any checkpoint and dataset, e.g. a model trained before they existed.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from read_vla.data.collator import ReadVLACollator
from read_vla.data.io import load_scenes
from read_vla.eval import constant_velocity
from read_vla.eval.command_following import command_following
from read_vla.eval.field_quality import field_quality, scene_blind_reference
from read_vla.eval.sensitivity import command_flip, image_sensitivity, state_spread, turning_mask
from read_vla.model import ReadVLAForPlanning

FORWARD_KEYS = (
    "input_ids",
    "attention_mask",
    "mm_token_type_ids",
    "pixel_values",
    "image_grid_thw",
    "velocity",
    "acceleration",
    "command_index",
)


@torch.no_grad()
def forward(model, collator, rows, batch_size):
    """Plans, field grid samples, risk states and masks of ``rows``."""
    out = {"plans": [], "values": [], "states": [], "non_drivable": [], "agents": []}
    for begin in range(0, len(rows), batch_size):
        batch = collator(rows[begin : begin + batch_size])
        output = model(**{k: v for k, v in batch.items() if k in FORWARD_KEYS})
        out["plans"].append(output.trajectory.float().numpy())
        out["values"].append(model.risk_field(output).sample_grid().float().numpy())
        out["states"].append(output.risk_hidden_states.float().numpy())
        out["non_drivable"].append(batch["non_drivable"].numpy())
        out["agents"].append(batch["agent_occupancy"].numpy())
    return {k: np.concatenate(v) for k, v in out.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", required=True, help="exported planner folder (save_pretrained)")
    parser.add_argument("--data", required=True, help="scene dataset folder")
    parser.add_argument("--split", default="test")
    parser.add_argument("--scenes", type=int, default=200, help="first N rows of the split")
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--min-pixels", type=int, default=None, help="image budget used in training")
    parser.add_argument("--seed", type=int, default=0, help="seed of the image shuffle")
    args = parser.parse_args()

    dataset, _ = load_scenes(args.data, args.split)
    rows = [dataset[i] for i in range(min(args.scenes, len(dataset)))]
    model = ReadVLAForPlanning.from_pretrained(args.model)
    config = model.config
    collator = ReadVLACollator(
        model.processor,
        config.num_risk_tokens,
        config.num_queries,
        grid=config.grid,
        min_pixels=args.min_pixels,
        max_pixels=None,
        padding_side="left",
        with_targets=True,
    )
    experts = np.stack([np.asarray(r["trajectory"], dtype=np.float64) for r in rows])
    groups = [r.get("group_id") or "" for r in rows]
    own = forward(model, collator, rows, args.batch_size)

    def plans_of(changed):
        return forward(model, collator, changed, args.batch_size)["plans"]

    def with_images(scenes, images):
        if list(scenes) == list(images):
            return own["plans"]
        return plans_of([dict(rows[i], image=rows[j]["image"]) for i, j in zip(scenes, images)])

    def with_commands(scenes, commands):
        return plans_of([dict(rows[i], command=c) for i, c in zip(scenes, commands)])

    image = image_sensitivity(with_images, experts, groups, args.seed)
    flip = command_flip(with_commands, experts)
    velocity = torch.tensor(np.stack([np.asarray(r["ego_velocity"], dtype=np.float64) for r in rows]))
    accel = torch.tensor(np.stack([np.asarray(r["ego_acceleration"], dtype=np.float64) for r in rows]))
    cv = constant_velocity(velocity, accel).numpy()
    turning = turning_mask(experts)

    def ade(plans, mask):
        return float(np.linalg.norm(plans[mask, :, :2] - experts[mask, :, :2], axis=-1).mean())

    follow = command_following(own["plans"], experts, groups)
    field = field_quality(own["values"], own["non_drivable"], own["agents"])
    blind = scene_blind_reference(own["non_drivable"], own["agents"])

    print(
        f"{len(rows)} scenes of {args.data} ({args.split}), {int(turning.sum())} turning, "
        f"{follow['num_groups']} counterfactual groups ({follow['num_members']} rows)"
    )
    print("| figure | model | baseline | ratio |")
    print("| --- | ---: | --- | ---: |")
    print(
        f"| ADE, shuffled image (m) | {image['ade_shuffled_image']:.3f} | own image: "
        f"{image['ade_own_image']:.3f} | {image['ade_ratio']:.2f}x |"
    )
    if turning.any():
        print(
            f"| ADE, turning scenes (m) | {ade(own['plans'], turning):.3f} | constant velocity: "
            f"{ade(cv, turning):.3f} | {ade(own['plans'], turning) / ade(cv, turning):.2f}x |"
        )
        print(
            f"| left/right final-pose gap, turning scenes (m) | {flip['final_gap_turning']:.2f} | "
            "command-blind: 0 | - |"
        )
    print(
        f"| command following | {follow['command_following']:.3f} | command-blind: "
        f"{follow['command_following_chance']:.3f} | "
        f"{follow['command_following'] / follow['command_following_chance']:.2f}x |"
    )
    for name in ("auroc_non_drivable", "auroc_agent"):
        print(
            f"| field {name} | {field[name]:.3f} | scene-blind: {blind[name]:.3f} | "
            f"{field[name] / blind[name]:.2f}x |"
        )
    print(f"| field across-scene spread | {field['relative_spread']:.3f} | scene-blind: 0 | - |")
    print(f"| risk-state spread | {state_spread(own['states']):.3f} | - | - |")


if __name__ == "__main__":
    main()
