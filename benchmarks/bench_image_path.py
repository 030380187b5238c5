"""Where is the scene lost? The non-drivable mask read out at each stage of the planner's image path.

A planner whose field ignores its image has lost the scene somewhere between the pixels and
the field. This script asks each stage in turn, on held-out scenes of the synthetic world,
how well the 80 x 64 non-drivable mask can be read from it, beside the scene-blind prior
(the train scenes' mean mask) as the named baseline:

1. **Linear read-outs** (ridge regression, penalty by 5-fold cross-validation on the train
   scenes) of the camera pixels, the image tokens the vision tower hands the language
   model, the language model's output states at the image tokens, and the risk states
   ``H_r`` that the field decoder reads. A stage that reads well while the next does not
   is where the scene is lost.
2. **Attention** of the risk tokens in each language-model layer: the share of their
   attention on image tokens, its entropy against uniform, and how differently the risk
   tokens look at the image (total-variation distance of each token's image attention
   from the tokens' mean). Risk tokens that all look at the image alike hand the decoder
   the same summary at every cell.
3. **The decoder alone**: the field decoder trained on the frozen risk states (the
   backbone as it is), read as the paper's decoder reads them and with the two options of
   ``RiskFieldDecoder`` (states standardised per token and feature, a projection of each
   cell's own); on one constant input for every scene (the level a decoder reaches under
   these losses without the scene, below the mean mask's because the losses mark a cell
   rather than rank it); and on an oracle input that hands each risk token its own 8 x 8 m
   block of the true mask (the decoder's and the losses' capacity). Beside them, a linear
   read-out of a single risk token's state: how much of the whole scene each state holds.
4. **Overfit**: the whole planner trained on a few scenes (``--overfit-scenes``), scored
   on those scenes.

Each figure is the held-out AUROC of non-drivable cells (the grid's outer ring left out, as
``read_vla.eval.field_quality``) with its gain over the prior::

    python benchmarks/bench_image_path.py --camera bev                  # the tiny base, top-down raster
    python benchmarks/bench_image_path.py --camera camera --base outputs/tiny_base
    python benchmarks/bench_image_path.py --camera bev --model outputs/tiny_bev/model   # a trained planner

With ``--model`` the stages are read from that planner's weights; otherwise from a fresh
planner of the tiny preset's configuration on ``--base`` (written by ``make_tiny_base``
when missing).

``--levers`` instead trains a fresh planner per lever (a change of the tiny base or the
planner, ``LEVERS``) for ``--lever-steps`` on the train scenes and scores its field and the
shuffled-image ADE ratio on the held-out ones, the preset first as the baseline::

    python benchmarks/bench_image_path.py --levers preset,init,positions,head64,risk20,tokens128,risk_code,decoder_reading
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch

from read_vla.data.collator import ReadVLACollator
from read_vla.data.synthetic import SyntheticConfig, make_scene_group
from read_vla.eval.field_quality import auroc, field_quality, interior_mask
from read_vla.field import FieldLossWeights, FieldTargets, field_loss
from read_vla.field.targets import rasterize_boxes
from read_vla.model.backbone import unwrap

sys.path.insert(0, str(Path(__file__).resolve().parent))
from image_path_levers import LEVERS, PRESET, lever_planner  # noqa: E402  (the levers, beside this script)

PENALTIES = (1.0, 10.0, 100.0, 1000.0, 10000.0)  # ridge penalties tried by cross-validation
INPUTS = ("input_ids", "attention_mask", "mm_token_type_ids", "pixel_values", "image_grid_thw")


# ---------------------------------------------------------------------------- data
def scene_rows(camera: str, count: int, seed: int) -> list[dict]:
    """The first row of ``count`` scenes of the tiny preset's world, drawn with ``camera``."""
    config = SyntheticConfig(
        image=camera, layout_weights=(0.1, 0.1, 0.4, 0.4), near_junction_prob=0.6, counterfactual_prob=0.0
    )
    return [make_scene_group(seed + index, config)[0] for index in range(count)]


def masks(rows: list[dict]) -> np.ndarray:
    """``(N, H * W)`` float non-drivable masks."""
    return np.stack([np.asarray(r["non_drivable"], dtype=np.float64).reshape(-1) for r in rows])


def agent_occupancy(row: dict, grid) -> torch.Tensor:
    """``(T, H, W)`` bool cells covered by the agents' future boxes (slice k at 0.5 (k + 1) s)."""
    T = grid.num_slices
    boxes = torch.as_tensor(np.asarray(row["agents"]["boxes"], dtype=np.float32).reshape(-1, T + 1, 5))
    valid = torch.as_tensor(np.asarray(row["agents"]["valid"], dtype=bool).reshape(-1, T + 1))
    return rasterize_boxes(boxes[:, 1:].transpose(0, 1).contiguous(), grid, valid=valid[:, 1:].T.contiguous())


def agents_soon(rows: list[dict], grid) -> np.ndarray:
    """``(N, H * W)`` float cells covered by the agents' boxes at the first slice (0.5 s)."""
    return np.stack([agent_occupancy(r, grid)[0].reshape(-1).numpy() for r in rows]).astype(np.float64)


# ---------------------------------------------------------------------------- read-outs
def ridge_predict(train_x: np.ndarray, train_y: np.ndarray, test_x: np.ndarray) -> np.ndarray:
    """Ridge predictions on standardised features, the penalty chosen by 5-fold CV on train."""
    mean, std = train_x.mean(0), train_x.std(0) + 1e-6
    a, b = (train_x - mean) / std, (test_x - mean) / std
    offset = train_y.mean(0)

    def solve(x, y, penalty):  # (F, targets), in the dual form: features outnumber rows here
        return x.T @ np.linalg.solve(x @ x.T + penalty * np.eye(len(x)), y - offset)

    folds = np.arange(len(a)) % 5
    errors = [
        sum(
            (
                (a[folds == f] @ solve(a[folds != f], train_y[folds != f], p) + offset - train_y[folds == f])
                ** 2
            ).sum()
            for f in range(5)
        )
        for p in PENALTIES
    ]
    return b @ solve(a, train_y, PENALTIES[int(np.argmin(errors))]) + offset


def mask_auroc(scores: np.ndarray, truth: np.ndarray, shape: tuple[int, int], among=None) -> float:
    """AUROC of ``(N, H * W)`` scores for the true cells, outer ring left out; ``among``: the
    ``(N, H * W)`` cells judged (the drivable ones, for agents), all by default."""
    inside = np.broadcast_to(interior_mask(*shape, 1).reshape(-1), scores.shape)
    if among is not None:
        inside = inside & among
    return auroc(scores[inside], truth[inside] > 0.5)


# ---------------------------------------------------------------------------- the planner's states
def make_planner(base: str | None, model: str | None):
    from read_vla.model import ReadVLAConfig, ReadVLAForPlanning

    if model is not None:
        return ReadVLAForPlanning.from_pretrained(model)
    if not Path(base).exists():
        from read_vla.testing import make_tiny_base

        make_tiny_base(base)
    return ReadVLAForPlanning.from_base(base, ReadVLAConfig(**PRESET))


def collator(planner, with_targets: bool) -> ReadVLACollator:
    config = planner.config
    return ReadVLACollator(
        planner.processor,
        config.num_risk_tokens,
        config.num_queries,
        grid=config.grid,
        min_pixels=None,  # the processor's own budget, as the recipe's data.min_pixels = null
        max_pixels=None,
        padding_side="left",
        with_targets=with_targets,
    )


@torch.no_grad()
def planner_states(planner, rows: list[dict], batch_size: int = 20) -> dict:
    """Image tokens, LM states at the image tokens and risk states ``(N, features)``, and attention."""
    vlm = planner.vision_language_model
    image_token = vlm.config.image_token_id
    tokens: list[torch.Tensor] = []

    def keep(module, inputs, output):
        first = output[0] if isinstance(output, tuple) else getattr(output, "pooler_output", output)
        tokens.append(first[0] if isinstance(first, (list, tuple)) else first)

    hook = vlm.visual.register_forward_hook(keep)
    backbone = unwrap(planner.backbone)
    implementation = backbone.config._attn_implementation
    backbone.set_attn_implementation("eager")  # attention weights are returned by eager attention only
    planner.eval()
    collate = collator(planner, with_targets=False)
    out = {"image tokens": [], "LM states at the image tokens": [], "risk states": []}
    attention: dict[int, list] = {}
    try:
        for begin in range(0, len(rows), batch_size):
            batch = collate(rows[begin : begin + batch_size])
            tokens.clear()
            first = begin == 0  # attention statistics from the first batch (eager attention)
            result = vlm(**{k: batch[k] for k in INPUTS}, use_cache=False, output_attentions=first)
            ids = batch["input_ids"]
            B = ids.shape[0]
            hidden = result.last_hidden_state
            risk = torch.isin(ids, planner.risk_token_ids)
            image = ids == image_token
            out["image tokens"].append(tokens[0].reshape(B, -1).float().numpy())
            out["LM states at the image tokens"].append(hidden[image].reshape(B, -1).float().numpy())
            out["risk states"].append(hidden[risk].reshape(B, -1).float().numpy())
            if first and result.attentions:
                for layer, weights in enumerate(result.attentions):  # (B, heads, L, L)
                    attention[layer] = attention_summary(weights.float(), risk, image)
    finally:
        hook.remove()
        backbone.set_attn_implementation(implementation)
    states = {k: np.concatenate(v) for k, v in out.items()}
    return {
        "states": states,
        "attention": attention,
        "grid": batch["image_grid_thw"][0].tolist(),
        "length": int(batch["attention_mask"][0].sum()),
    }


def logit_caps(planner) -> list[float]:
    """The largest attention logit each language-model layer can form (Qwen3's QK-norm).

    Qwen3 normalises every query and key head to RMS 1 before the dot product and scales it by
    ``head_dim ** -0.5``, so a logit is at most ``sqrt(head_dim) * max|g_q| * max|g_k|`` with
    ``g`` the norms' gains (1 at initialisation): 4 for a head width of 16. Against ``L - 1``
    keys at logit 0 one key then takes at most ``e^cap / (e^cap + L - 1)`` of the attention.
    """
    layers = planner.vision_language_model.language_model.layers
    caps = []
    for layer in layers:
        attention = layer.self_attn
        gain = attention.q_norm.weight.abs().max() * attention.k_norm.weight.abs().max()
        caps.append(float(attention.head_dim**0.5 * gain))
    return caps


def attention_summary(weights: torch.Tensor, risk: torch.Tensor, image: torch.Tensor) -> dict:
    """Risk tokens' attention on image tokens: share, entropy (nats) and spread across tokens."""
    share, entropy, spread = [], [], []
    for b in range(weights.shape[0]):
        on_image = weights[b][:, risk[b]][:, :, image[b]]  # (heads, Nr, image tokens)
        total = on_image.sum(-1, keepdim=True)
        p = on_image / total.clamp_min(1e-12)
        share.append(total.mean().item())
        entropy.append(-(p * p.clamp_min(1e-12).log()).sum(-1).mean().item())
        spread.append(0.5 * (p - p.mean(1, keepdim=True)).abs().sum(-1).mean().item())
    return {
        "share": float(np.mean(share)),
        "entropy": float(np.mean(entropy)),
        "uniform_entropy": math.log(int(image[0].sum())),
        "spread": float(np.mean(spread)),
    }


# ---------------------------------------------------------------------------- decoder fits
def train_decoder(
    planner,
    inputs: torch.Tensor,
    rows: list[dict],
    train: int,
    steps: int,
    seed: int,
    standardize_tokens: bool = False,
    cell_projection: bool = False,
    image_maps: torch.Tensor | None = None,
) -> np.ndarray:
    """Fit a fresh field decoder of the planner's shape to the first ``train`` rows of ``inputs``
    (risk states ``(N, Nr, d)`` or a BEV map ``(N, d, h, w)``) with the planner's non-drivable and
    sparsity constraints; return the held-out rows' fields ``(N - train, T, H * W)``.
    ``standardize_tokens`` and ``cell_projection`` choose the decoder's reading of risk states;
    ``image_maps`` ``(N, d, h, w)``, the LM's image-token states, adds its image view."""
    from read_vla.model.field_decoder import RiskFieldDecoder

    config = planner.config
    non_drivable = torch.stack([torch.as_tensor(np.asarray(r["non_drivable"])) for r in rows])
    occupancy = torch.stack([agent_occupancy(r, config.grid) for r in rows])
    torch.manual_seed(seed)
    decoder = RiskFieldDecoder(
        inputs.shape[1] if inputs.dim() == 4 else inputs.shape[-1],
        config.grid,
        config.decoder_channels,
        tuple(config.risk_grid),
        config.sigma_min,
        config.sigma_max,
        standardize_tokens=standardize_tokens,
        cell_projection=cell_projection,
        image_view=image_maps is not None,
    )

    def decode(index):
        return decoder(inputs[index], None if image_maps is None else image_maps[index])

    optimizer = torch.optim.AdamW(decoder.parameters(), lr=5e-3)
    weights = FieldLossWeights(
        ndr=config.field_weight_ndr, agent=0.0, reg=config.field_weight_reg, gt=0.0, res=0.0
    )
    generator = torch.Generator().manual_seed(seed)
    B = inputs.shape[0]
    for _ in range(steps):
        index = torch.randint(train, (8,), generator=generator)
        field = decode(index)
        zeros = torch.zeros(len(index), 2)
        loss, _ = field_loss(
            field,
            FieldTargets(
                trajectory=torch.zeros(len(index), 8, 3),
                velocity=zeros,
                residual_scale=torch.ones(8),
                non_drivable=non_drivable[index],
                agent_occupancy=occupancy[index],
            ),
            weights,
        )
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    decoder.eval()
    with torch.no_grad():
        chunks = [torch.arange(b, min(b + 32, B)) for b in range(train, B, 32)]
        values = torch.cat([decode(index).sample_grid() for index in chunks])
    return values.flatten(2).numpy()  # (N_test, T, H * W)


def oracle_inputs(rows: list[dict], token_grid: tuple[int, int], shape: tuple[int, int]) -> torch.Tensor:
    """``(N, h * w, cells)``: each risk token holds its own block of the true mask."""
    h, w = token_grid
    H, W = shape
    mask = torch.stack([torch.as_tensor(np.asarray(r["non_drivable"]), dtype=torch.float32) for r in rows])
    blocks = mask.view(-1, h, H // h, w, W // w).permute(0, 1, 3, 2, 4)
    return blocks.reshape(len(rows), h * w, (H // h) * (W // w))


# ---------------------------------------------------------------------------- overfit
def train_planner(planner, rows: list[dict], steps: int, seed: int) -> None:
    """Train the whole planner on ``rows``: all its losses, the tiny preset's two rates, batch 8."""
    collate = collator(planner, with_targets=True)
    heads = ("field_decoder.", "trajectory_head.")
    named = [(n, p) for n, p in planner.named_parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(
        [
            {"params": [p for n, p in named if not n.startswith(heads)], "lr": 1e-3},
            {"params": [p for n, p in named if n.startswith(heads)], "lr": 5e-3},
        ],
        weight_decay=0.0,
    )
    generator = torch.Generator().manual_seed(seed)
    planner.train()
    for _ in range(steps):
        index = torch.randint(len(rows), (8,), generator=generator).tolist()
        loss = planner(**collate([rows[i] for i in index])).loss
        optimizer.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(planner.parameters(), 1.0)
        optimizer.step()
    planner.eval()


@torch.no_grad()
def planner_fields(planner, rows: list[dict]) -> np.ndarray:
    """The planner's fields on ``rows`` ``(N, T, H * W)``."""
    planner.eval()
    collate = collator(planner, with_targets=True)
    fields = [
        planner(
            **{k: v for k, v in collate(rows[b : b + 16]).items() if k != "trajectory"}
        ).field.sample_grid()
        for b in range(0, len(rows), 16)
    ]
    return torch.cat(fields).flatten(2).numpy()


@torch.no_grad()
def shuffled_image_ratio(planner, rows: list[dict]) -> float:
    """ADE of the plans when each row shows the next row's image, over the ADE with its own."""
    collate = collator(planner, with_targets=True)
    own, shuffled = [], []
    for b in range(0, len(rows), 16):
        chunk = rows[b : b + 16]
        other = [dict(r, image=chunk[(i + 1) % len(chunk)]["image"]) for i, r in enumerate(chunk)]
        expert = collate(chunk)["trajectory"][..., :2]
        for shown, out in ((chunk, own), (other, shuffled)):
            batch = {k: v for k, v in collate(shown).items() if k != "trajectory"}
            out.append((planner(**batch).trajectory[..., :2] - expert).norm(dim=-1).mean(-1))
    return float(torch.cat(shuffled).mean() / torch.cat(own).mean())


def run_levers(args, rows: list[dict], train: int, truth: np.ndarray) -> None:
    """Train a fresh planner per lever on the train scenes; score its field and plans held out."""
    import tempfile

    names = [n.strip() for n in args.levers.split(",") if n.strip()]
    unknown = [n for n in names if n not in LEVERS]
    if unknown:
        raise SystemExit(f"bench_image_path.py: unknown lever(s) {unknown}; choose from {', '.join(LEVERS)}")
    held_out = rows[train:]
    print(
        f"{args.camera} images; each lever trained {args.lever_steps} steps on {train} scenes, scored on {len(held_out)}"
    )
    print(
        "| lever | non-drivable AUROC | minus prior | agent AUROC (mean over slices) | shuffled-image ADE ratio "
        "| non-drivable AUROC, outer ring left out | agents at 0.5 s |"
    )
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: |")
    for name in names:
        with tempfile.TemporaryDirectory() as folder:
            planner = lever_planner(name, Path(folder) / "base", args.stage1_base)
            grid = planner.config.grid
            if name == "preset":
                prior = np.broadcast_to(truth[:train].mean(0), truth[train:].shape)
                baseline = mask_auroc(prior, truth[train:], (grid.height, grid.width))
                print(f"| scene-blind prior | {baseline:.3f} | - | - | - |")
            train_planner(planner, rows[:train], args.lever_steps, args.seed)
            values = planner_fields(planner, held_out).reshape(
                len(held_out), grid.num_slices, grid.height, grid.width
            )
            occupancy = np.stack([agent_occupancy(r, grid).numpy() for r in held_out])
            quality = field_quality(
                values, truth[train:].reshape(-1, grid.height, grid.width) > 0.5, occupancy
            )
            prior = np.broadcast_to(truth[:train].mean(0), truth[train:].shape)
            shape = (grid.height, grid.width)
            baseline = mask_auroc(prior, truth[train:], shape)
            flat = values.reshape(len(held_out), grid.num_slices, -1)
            ring = mask_auroc(flat.mean(1), truth[train:], shape)  # as the read-outs score it
            soon = mask_auroc(flat[:, 0], agents_soon(held_out, grid), shape, truth[train:] < 0.5)
            print(
                f"| {LEVERS[name][0]} | {quality['auroc_non_drivable']:.3f} | "
                f"{quality['auroc_non_drivable'] - baseline:+.3f} | {quality['auroc_agent']:.3f} | "
                f"{shuffled_image_ratio(planner, held_out):.3f}x | {ring:.3f} | {soon:.3f} |",
                flush=True,
            )


# ---------------------------------------------------------------------------- main
def print_pixel_slices(pixels: np.ndarray, rows: list[dict], grid, train: int, drivable: np.ndarray) -> None:
    """The pixels' ridge read-out of the agents at each slice (one table row)."""
    shape = (grid.height, grid.width)
    occupancy = np.stack([agent_occupancy(r, grid).reshape(grid.num_slices, -1).numpy() for r in rows])
    per_slice = []
    for k in range(grid.num_slices):
        target = occupancy[:, k].astype(np.float64)
        prediction = ridge_predict(pixels[:train], target[:train], pixels[train:])
        per_slice.append(mask_auroc(prediction, target[train:], shape, drivable))
    print(
        "| linear read-out of the pixels, agents at each slice 0.5-4 s | "
        + ", ".join(f"{v:.3f}" for v in per_slice)
        + f" | mean {np.mean(per_slice):.3f} | | |"
    )


def overfit_row(planner, few: list[dict], truth: np.ndarray, agents: np.ndarray, shape, args) -> None:
    """Stage 4: the whole planner trained on ``few`` scenes, scored on them (one table row)."""
    train_planner(planner, few, args.overfit_steps, args.seed)
    values = planner_fields(planner, few)  # (n, T, H * W)
    n = len(few)
    own = np.broadcast_to(truth[:n].mean(0), (n, truth.shape[1]))
    value = mask_auroc(values.mean(1), truth[:n], shape)
    agent = mask_auroc(values[:, 0], agents[:n], shape, truth[:n] < 0.5)
    own_agent = mask_auroc(
        np.broadcast_to(agents[:n].mean(0), (n, truth.shape[1])), agents[:n], shape, truth[:n] < 0.5
    )
    print(
        f"| whole planner overfitted on {n} scenes ({args.overfit_steps} steps), scored on those scenes "
        f"(against their own mean masks) | {value:.3f} | {value - mask_auroc(own, truth[:n], shape):+.3f} | | "
        f"{agent:.3f} ({agent - own_agent:+.3f}) |"
    )


def print_attention(planner, read: dict) -> None:
    """Stage 2: the risk tokens' attention on the image tokens, one row per layer."""
    print("\nrisk tokens' attention on the image tokens (first batch):")
    print(
        "| layer | share of attention on image tokens | entropy (nats) | uniform | spread across risk tokens (TV) "
        "| logit cap (QK-norm) | most one key can take |"
    )
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: |")
    caps = logit_caps(planner)
    length = read["length"]
    for layer, stats in read["attention"].items():
        cap = caps[layer]
        print(
            f"| {layer} | {stats['share']:.3f} | {stats['entropy']:.2f} | {stats['uniform_entropy']:.2f} | "
            f"{stats['spread']:.3f} | {cap:.1f} | {math.exp(cap) / (math.exp(cap) + length - 1):.2f} "
            f"(of {length} tokens) |"
        )


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--camera", choices=("bev", "camera"), default="bev", help="the synthetic image")
    parser.add_argument("--base", default="outputs/tiny_base", help="tiny base of a fresh planner")
    parser.add_argument("--model", default=None, help="a trained planner to read instead")
    parser.add_argument(
        "--stage1-base",
        default="outputs/qa_tiny_bev/model",
        help="the stage-1 (driving QA) model the lever stage1 starts from",
    )
    parser.add_argument("--scenes", type=int, default=600, help="scenes: 80%% train, 20%% held out")
    parser.add_argument(
        "--decoder-steps", type=int, default=300, help="steps of each decoder fit (0: skip them)"
    )
    parser.add_argument("--overfit-scenes", type=int, default=32, help="scenes of the overfit test")
    parser.add_argument("--overfit-steps", type=int, default=300, help="steps of the overfit test (0: skip)")
    parser.add_argument(
        "--levers", default="", help=f"comma-separated levers to train and score instead: {', '.join(LEVERS)}"
    )
    parser.add_argument("--lever-steps", type=int, default=300, help="training steps of each lever")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: all cores)")
    return parser.parse_args()


def main() -> None:
    args = parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    start = time.time()
    rows = scene_rows(args.camera, args.scenes, seed=10_000 * (args.seed + 1))
    train = int(0.8 * len(rows))
    truth = masks(rows)
    if args.levers:
        run_levers(args, rows, train, truth)
        return
    planner = make_planner(args.base, args.model)
    grid = planner.config.grid
    shape = (grid.height, grid.width)
    prior = np.broadcast_to(truth[:train].mean(0), truth[train:].shape)
    baseline = mask_auroc(prior, truth[train:], shape)
    source = args.model or f"a fresh tiny-preset planner on {args.base}"
    print(f"{source}; {args.camera} images; {train} train / {len(rows) - train} held-out scenes")
    print(f"scene-blind prior (train scenes' mean mask): non-drivable AUROC {baseline:.3f}\n")

    agents = agents_soon(rows, grid)
    drivable = truth[train:] < 0.5
    agent_prior = np.broadcast_to(agents[:train].mean(0), agents[train:].shape)
    agent_baseline = mask_auroc(agent_prior, agents[train:], shape, drivable)
    print(f"agents' boxes at 0.5 s among drivable cells: scene-blind prior AUROC {agent_baseline:.3f}\n")

    def row(stage: str, value: float, agent: float | None = None) -> None:
        agent_text = "" if agent is None else f"{agent:.3f} ({agent - agent_baseline:+.3f})"
        print(f"| {stage} | {value:.3f} | {value - baseline:+.3f} | {value / baseline:.2f}x | {agent_text} |")

    def read_out(stage: str, x: np.ndarray) -> None:  # ridge read-outs of both masks
        value = mask_auroc(ridge_predict(x[:train], truth[:train], x[train:]), truth[train:], shape)
        agent = mask_auroc(
            ridge_predict(x[:train], agents[:train], x[train:]), agents[train:], shape, drivable
        )
        row(stage, value, agent)

    print(
        "| stage | non-drivable AUROC (held out) | minus prior | / prior | agents at 0.5 s AUROC (minus prior) |"
    )
    print("| --- | ---: | ---: | ---: | ---: |")
    pixels = np.stack(
        [np.asarray(r["image"].convert("RGB").resize((32, 40))).reshape(-1) / 255.0 for r in rows]
    )
    read_out("linear read-out of the pixels (40 x 32 RGB)", pixels)
    # One frame shows where the agents are, not where they go: the pixels' read-out per slice is
    # the ceiling of the evaluation's agent AUROC (its mean over the slices).
    print_pixel_slices(pixels, rows, grid, train, drivable)
    read = planner_states(planner, rows)
    for name, x in read["states"].items():
        read_out(f"linear read-out of the {name}", x)

    risk_states = torch.tensor(read["states"]["risk states"]).view(
        len(rows), planner.config.num_risk_tokens, -1
    )
    read_out("linear read-out of one risk token's state (token 0)", risk_states[:, 0].numpy())

    def decoded(stage: str, inputs: torch.Tensor, **reading) -> None:
        if not args.decoder_steps:  # --decoder-steps 0: no decoder fits
            return
        values = train_decoder(planner, inputs, rows, train, args.decoder_steps, args.seed, **reading)
        agent = mask_auroc(values[:, 0], agents[train:], shape, drivable)
        row(
            f"field decoder fitted on {stage} ({args.decoder_steps} steps)",
            mask_auroc(values.mean(1), truth[train:], shape),
            agent,
        )

    torch.manual_seed(args.seed)
    decoded(
        "one constant input for every scene (the decoder's own scene-blind level under these losses)",
        torch.randn(1, *risk_states.shape[1:]).expand_as(risk_states).contiguous(),
    )
    decoded("the frozen risk states", risk_states)
    decoded(
        "the frozen risk states, standardised per token and feature (running statistics)",
        risk_states,
        standardize_tokens=True,
    )
    decoded(
        "the frozen risk states, standardised, then a projection of each token's own cell",
        risk_states,
        standardize_tokens=True,
        cell_projection=True,
    )
    h, w = (int(v) // planner.processor.image_processor.merge_size for v in read["grid"][1:])
    image_states = torch.tensor(read["states"]["LM states at the image tokens"]).view(len(rows), h, w, -1)
    decoded(
        "the frozen risk states and, through its image view, the LM image states (decoder_image_view)",
        risk_states,
        image_maps=image_states.permute(0, 3, 1, 2).contiguous(),
    )
    decoded(
        "the same, and a projection of each cell's own (decoder_cell_projection)",
        risk_states,
        cell_projection=True,
        image_maps=image_states.permute(0, 3, 1, 2).contiguous(),
    )
    if args.camera == "bev":
        # The top-down raster's token grid is a BEV map (image rows far to near, columns left to
        # right): the same decoder on the LM's image states, as a BEV planner decodes its map.
        decoded(
            f"the frozen LM image states as a {h} x {w} BEV map",
            image_states.flip(1, 2).permute(0, 3, 1, 2).contiguous(),
        )
    decoded(
        "the oracle (each risk token its block of the true mask)",
        oracle_inputs(rows, tuple(planner.config.risk_grid), shape),
    )
    if args.overfit_steps:
        overfit_row(planner, rows[: args.overfit_scenes], truth, agents, shape, args)
    print_attention(planner, read)
    print(f"\n{time.time() - start:.0f} s")


if __name__ == "__main__":
    main()
