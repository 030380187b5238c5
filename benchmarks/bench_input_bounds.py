"""How much can the image buy? ADE of predictors that see the ego state only, or the scene too.

A planner that ignores its image can still reach the ADE of the best predictor of the plan
from what the action head is given without it (speed, acceleration, command). One that reads
its image perfectly can at best reach the ADE of a predictor also given the scene quantities
the image shows (the route's shape ahead, which includes where a junction's turn starts; the
nearest vehicle in the ego's path and its speed; a red light's and the junction's distance).
The gap between the two is what the image can buy in this world: when it is small, no
planner's ADE can depend much on its image, whatever the model.

Each predictor is a small MLP fitted on the train rows (offsets from the constant-velocity
rollout, early-stopped on the validation rows) and scored on the test rows, beside the
image-blind predictor's ADE as the named baseline::

    .venv/bin/python benchmarks/bench_input_bounds.py --data outputs/data/synthetic_tiny_v2

The scene quantities come from the rows' map and agent fields (``route``, ``agents``,
``red_lights``, ``intersections``), which a planner never sees: they stand for what a
perfect reading of the image would give.

With ``--model`` (an exported planner) it also asks whether the model can see them: linear
probes (ridge regression) of its risk states and of the image tokens its vision tower hands
the language model, each beside the command's one-hot, against the command alone; with
``--untrained BASE`` the same probes of a fresh planner of the same configuration on that
base (the states at initialisation)::

    .venv/bin/python benchmarks/bench_input_bounds.py --data outputs/data/synthetic_tiny_v2 \
        --model outputs/tiny/model --untrained outputs/tiny_base --min-pixels 131072
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from read_vla.conventions import COMMANDS, NUM_POSES, POSE_DT
from read_vla.data.io import load_scenes
from read_vla.data.schema import red_lights_at
from read_vla.eval.sensitivity import turning_mask

ROUTE_ARCS = np.arange(5.0, 65.0, 5.0)  # metres of route ahead at which its (x, y) is a feature
FAR = 80.0  # metres: "nothing ahead" for the distance features
LANE_HALF_WIDTH = 2.0  # metres from the route under which an agent is in the ego's path
PROBE_ROWS = 400  # train rows the probes are fitted on
PROBE_PENALTIES = (0.1, 1.0, 10.0, 100.0, 1000.0, 10000.0)  # ridge penalties, chosen by 5-fold CV
ENTRIES = {  # feature groups beside the ego state: name -> slice of scene_features' output
    "route shape": slice(0, 2 * len(ROUTE_ARCS)),
    "vehicle ahead": slice(2 * len(ROUTE_ARCS), 2 * len(ROUTE_ARCS) + 2),
    "red light, junction": slice(2 * len(ROUTE_ARCS) + 2, 2 * len(ROUTE_ARCS) + 4),
}


def ego_features(row: dict) -> np.ndarray:
    """What the action head sees without the image: speed, acceleration ``(ax, ay)``, command one-hot."""
    command = np.zeros(len(COMMANDS))
    command[COMMANDS.index(row["command"])] = 1.0
    return np.concatenate([np.asarray(row["ego_velocity"])[:1], np.asarray(row["ego_acceleration"]), command])


def _route_arc(route: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The route from its point nearest the ego on, and the arc length of each point."""
    start = int(np.argmin(np.hypot(route[:, 0], route[:, 1])))
    route = route[start:]
    return route, np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(route, axis=0).T))])


def _along(route: np.ndarray, arc: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Arc length of the route point nearest each of ``points (P, 2)``, and the distance to it."""
    distance = np.linalg.norm(route[None] - points[:, None], axis=-1)  # (P, N)
    nearest = distance.argmin(axis=1)
    return arc[nearest], distance[np.arange(len(points)), nearest]


def scene_features(row: dict) -> np.ndarray:
    """What the image shows: route ``(x, y)`` at ``ROUTE_ARCS``, the vehicle ahead, signal and junction."""
    route, arc = _route_arc(np.asarray(row["route"], dtype=np.float64))
    shape = [np.interp(ROUTE_ARCS, arc, route[:, 0]), np.interp(ROUTE_ARCS, arc, route[:, 1])]
    ahead = [FAR, 0.0]  # gap along the route and speed of the nearest agent in the ego's path
    boxes = np.asarray(row["agents"]["boxes"], dtype=np.float64)
    if len(boxes):
        s, lateral = _along(route, arc, boxes[:, 0, :2])
        in_path = (s > 0.5) & (lateral < LANE_HALF_WIDTH)
        if in_path.any():
            nearest = np.flatnonzero(in_path)[s[in_path].argmin()]
            speed = np.hypot(*np.asarray(row["agents"]["velocity"], dtype=np.float64)[nearest])
            ahead = [float(s[nearest]), float(speed)]
    red_now = red_lights_at(row, 0)
    red = float(np.asarray(red_now[0])[:, 0].min()) if red_now else FAR
    junction = FAR
    if row["intersections"]:
        s, lateral = _along(route, arc, np.asarray(row["intersections"][0], dtype=np.float64))
        if (lateral < 3.0).any():
            junction = float(s.min())
    return np.concatenate([*shape, ahead, [min(red, FAR), min(junction, FAR)]])


def constant_velocity_xy(rows: list[dict]) -> np.ndarray:
    """``(N, K, 2)`` constant-velocity positions: the offsets' origin."""
    times = POSE_DT * np.arange(1, NUM_POSES + 1)
    speed = np.array([float(np.asarray(r["ego_velocity"])[0]) for r in rows])
    return np.stack([speed[:, None] * times, np.zeros((len(rows), NUM_POSES))], axis=-1)


def fit_predict(features: dict, offsets: dict, seed: int, steps: int) -> np.ndarray:
    """Fit an MLP from features to offsets on ``train`` (best ``validation`` ADE), predict ``test``.

    Args:
        features: ``{"train", "validation", "test"}`` -> ``(N, F)`` arrays.
        offsets: the same splits -> ``(N, 2K)`` expert offsets from the constant-velocity rollout.

    Returns:
        ``(N_test, K, 2)`` predicted offsets.
    """
    torch.manual_seed(seed)
    mean, std = features["train"].mean(0), features["train"].std(0) + 1e-6
    x = {k: torch.tensor((v - mean) / std, dtype=torch.float32) for k, v in features.items()}
    y = {k: torch.tensor(v, dtype=torch.float32).view(-1, NUM_POSES, 2) for k, v in offsets.items()}
    net = torch.nn.Sequential(
        torch.nn.Linear(x["train"].shape[1], 256),
        torch.nn.GELU(),
        torch.nn.Linear(256, 256),
        torch.nn.GELU(),
        torch.nn.Linear(256, 2 * NUM_POSES),
    )
    optimizer = torch.optim.AdamW(net.parameters(), lr=3e-3, weight_decay=1e-4)

    def ade(split: str, index=slice(None)) -> torch.Tensor:
        error = net(x[split][index]).view(-1, NUM_POSES, 2) - y[split][index]
        return error.norm(dim=-1).mean()

    best, state = float("inf"), None
    for step in range(steps):
        batch = torch.randint(len(x["train"]), (256,))
        loss = ade("train", batch)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        if step % 50 == 0:
            with torch.no_grad():
                score = float(ade("validation"))
            if score < best:
                best, state = score, {k: v.clone() for k, v in net.state_dict().items()}
    net.load_state_dict(state)
    with torch.no_grad():
        return net(x["test"]).view(-1, NUM_POSES, 2).numpy()


# ---------------------------------------------------------------------------- probes
def probe_targets(scene: np.ndarray) -> tuple[list[str], np.ndarray]:
    """Probed quantities of ``scene_features`` rows ``(N, F)``: names and ``(N, 5)`` values."""
    n = len(ROUTE_ARCS)
    at = {float(a): i for i, a in enumerate(ROUTE_ARCS)}
    columns = {
        "route y at 20 m": n + at[20.0],
        "route y at 40 m": n + at[40.0],
        "gap to vehicle ahead": ENTRIES["vehicle ahead"].start,
        "red light distance": ENTRIES["red light, junction"].start,
        "junction distance": ENTRIES["red light, junction"].start + 1,
    }
    return list(columns), scene[:, list(columns.values())]


def ridge_r2(train_x: np.ndarray, train_y: np.ndarray, test_x: np.ndarray, test_y: np.ndarray) -> np.ndarray:
    """Test ``R^2`` per target column of ridge regression on standardised features.

    The penalty (one for all targets) is the best of ``PROBE_PENALTIES`` by 5-fold
    cross-validation on the train rows.
    """
    mean, std = train_x.mean(0), train_x.std(0) + 1e-6
    a, b = (train_x - mean) / std, (test_x - mean) / std
    offset = train_y.mean(0)

    def solve(x, y, penalty):  # weights (F, targets); the dual form when F exceeds the rows
        if x.shape[1] > x.shape[0]:
            return x.T @ np.linalg.solve(x @ x.T + penalty * np.eye(len(x)), y - offset)
        return np.linalg.solve(x.T @ x + penalty * np.eye(x.shape[1]), x.T @ (y - offset))

    folds = np.arange(len(a)) % 5
    cv = [
        sum(
            (
                (a[folds == f] @ solve(a[folds != f], train_y[folds != f], p) + offset - train_y[folds == f])
                ** 2
            ).sum()
            for f in range(5)
        )
        for p in PROBE_PENALTIES
    ]
    weights = solve(a, train_y, PROBE_PENALTIES[int(np.argmin(cv))])
    residual = ((b @ weights + offset - test_y) ** 2).sum(0)
    return 1.0 - residual / ((test_y - test_y.mean(0)) ** 2).sum(0)


@torch.no_grad()
def model_states(model, rows: list[dict], min_pixels: int | None, batch_size: int = 16):
    """``(risk states (N, Nr * d), image tokens (N, tokens * d))`` of ``rows`` (one image size)."""
    from read_vla.data.collator import ReadVLACollator

    config = model.config
    collator = ReadVLACollator(
        model.processor,
        config.num_risk_tokens,
        config.num_queries,
        grid=config.grid,
        min_pixels=min_pixels,
        max_pixels=None,
        padding_side="left",
        with_targets=False,
    )
    images: list[torch.Tensor] = []

    def keep_image_tokens(module, inputs, output):
        first = output[0] if isinstance(output, tuple) else getattr(output, "pooler_output", output)
        images.append(first[0] if isinstance(first, (list, tuple)) else first)

    hook = model.vision_language_model.visual.register_forward_hook(keep_image_tokens)
    names = {"input_ids", "attention_mask", "mm_token_type_ids", "pixel_values", "image_grid_thw"}
    names |= {"velocity", "acceleration", "command_index"}
    risk, image = [], []
    model.eval()
    try:
        for begin in range(0, len(rows), batch_size):
            batch = collator(rows[begin : begin + batch_size])
            images.clear()
            output = model(**{k: v for k, v in batch.items() if k in names})
            B = output.risk_hidden_states.shape[0]
            risk.append(output.risk_hidden_states.float().reshape(B, -1).numpy())
            image.append(images[0].float().reshape(B, -1).numpy())
    finally:
        hook.remove()
    return np.concatenate(risk), np.concatenate(image)


def probe_table(name: str, model, rows: dict, scene: dict, min_pixels: int | None) -> None:
    """Print the probes' test ``R^2`` of ``model`` (train: the first ``PROBE_ROWS`` train rows)."""
    train_rows = rows["train"][:PROBE_ROWS]
    targets, train_y = probe_targets(scene["train"][:PROBE_ROWS])
    _, test_y = probe_targets(scene["test"])
    command = {
        k: np.stack([ego_features(r)[3:] for r in v])
        for k, v in (("train", train_rows), ("test", rows["test"]))
    }
    states = {
        "train": model_states(model, train_rows, min_pixels),
        "test": model_states(model, rows["test"], min_pixels),
    }
    # The command alone predicts the route's side well; the states are asked for the rest: each
    # quantity less its mean under the row's command (fitted on the train rows).
    counts = command["train"].sum(0) + 1e-9
    means = (command["train"].T @ train_y) / counts[:, None]  # (commands, targets)
    rest = {"train": train_y - command["train"] @ means, "test": test_y - command["test"] @ means}
    print(
        f"\nlinear probes of {name}: test R^2 ({len(train_rows)} train rows, {len(rows['test'])} test rows)"
    )
    print("| features | target | " + " | ".join(targets) + " |")
    print("| --- | --- |" + " ---: |" * len(targets))
    command_r2 = 1 - ((test_y - command["test"] @ means) ** 2).sum(0) / ((test_y - test_y.mean(0)) ** 2).sum(
        0
    )
    print(
        "| command alone (its per-command mean) | the quantity | "
        + " | ".join(f"{v:.2f}" for v in command_r2)
        + " |"
    )
    pixels = {  # the baseline: the camera image itself, 32 x 16 RGB
        k: np.stack([np.asarray(r["image"].convert("RGB").resize((32, 16))).reshape(-1) / 255.0 for r in v])
        for k, v in (("train", train_rows), ("test", rows["test"]))
    }
    features = {"camera pixels (32 x 16)": pixels, "image tokens": {k: v[1] for k, v in states.items()}}
    features["risk states"] = {k: v[0] for k, v in states.items()}
    for label, x in features.items():
        r2 = ridge_r2(x["train"], rest["train"], x["test"], rest["test"])
        print(f"| {label} | what the command leaves | " + " | ".join(f"{v:.2f}" for v in r2) + " |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True, help="scene dataset folder with train/validation/test")
    parser.add_argument("--steps", type=int, default=3000, help="MLP optimizer steps")
    parser.add_argument("--seeds", type=int, default=2, help="MLP seeds averaged")
    parser.add_argument("--model", default=None, help="exported planner whose states are probed")
    parser.add_argument(
        "--untrained", default=None, help="base folder: also probe a fresh planner like --model"
    )
    parser.add_argument("--min-pixels", type=int, default=None, help="image budget used in training")
    args = parser.parse_args()
    torch.set_num_threads(1)

    splits, _ = load_scenes(args.data)
    rows = {name: list(splits[name]) for name in ("train", "validation", "test")}
    ego = {k: np.stack([ego_features(r) for r in v]) for k, v in rows.items()}
    scene = {k: np.stack([scene_features(r) for r in v]) for k, v in rows.items()}
    origin = {k: constant_velocity_xy(v) for k, v in rows.items()}
    expert = {
        k: np.stack([np.asarray(r["trajectory"], dtype=np.float64)[:, :2] for r in v])
        for k, v in rows.items()
    }
    offsets = {k: (expert[k] - origin[k]).reshape(len(rows[k]), -1) for k in rows}
    turning = turning_mask(np.stack([np.asarray(r["trajectory"], dtype=np.float64) for r in rows["test"]]))

    def errors(plans: np.ndarray) -> np.ndarray:  # (N,) ADE of each test row
        return np.linalg.norm(plans - expert["test"], axis=-1).mean(axis=1)

    predictors = {"ego state and command (image-blind)": slice(0, 0)}
    predictors.update({f"+ {name}": part for name, part in ENTRIES.items()})
    predictors["+ all scene quantities (image oracle)"] = slice(0, scene["train"].shape[1])
    results = {"constant velocity": errors(origin["test"])}
    for name, part in predictors.items():
        features = {k: np.concatenate([ego[k], scene[k][:, part]], axis=1) for k in rows}
        runs = [fit_predict(features, offsets, seed, args.steps) for seed in range(args.seeds)]
        results[name] = np.mean([errors(origin["test"] + run) for run in runs], axis=0)

    blind = results["ego state and command (image-blind)"].mean()
    print(
        f"{args.data}: fitted on {len(rows['train'])} train rows, scored on {len(rows['test'])} test rows "
        f"({int(turning.sum())} turning); MLP mean of {args.seeds} seeds"
    )
    print("| predictor | ADE (m) | ADE turning (m) | ADE straight (m) | image-blind / this |")
    print("| --- | ---: | ---: | ---: | ---: |")
    for name, error in results.items():
        print(
            f"| {name} | {error.mean():.3f} | {error[turning].mean():.3f} | {error[~turning].mean():.3f} | "
            f"{blind / error.mean():.2f}x |"
        )
    if args.model is None:
        return
    from read_vla.model import ReadVLAForPlanning

    torch.manual_seed(0)
    trained = ReadVLAForPlanning.from_pretrained(args.model)
    models = {f"{args.model} (trained)": trained}
    if args.untrained is not None:
        statistics = {k: v.clone() for k, v in trained.statistics.items()}
        models[f"a fresh planner on {args.untrained}"] = ReadVLAForPlanning.from_base(
            args.untrained, trained.config, statistics=statistics
        )
    for name, model in reversed(models.items()):
        probe_table(name, model, rows, scene, args.min_pixels)


if __name__ == "__main__":
    main()
