"""Can the gated driving questions be answered from the pixels at all? A small CNN's held-out accuracy.

Stage 1 must give a tiny base that answers the road's bend, a lead vehicle within 30 m and
the light for our lane (``read_vla.data.driving_qa.GATED_KINDS``). When a stage-1 model
answers a kind with its commonest answer, either the image does not show it at the
camera's resolution or the model does not learn to read it. This benchmark tells the two
apart: a small convolutional network (four 3 x 3 blocks on a stride-2 stem, global pooling
to a 2 x 4 grid, one linear head per kind) is fitted on the train split's images and answers,
and scored on the test split, beside the commonest answer of each kind (the named baseline)::

    .venv/bin/python benchmarks/bench_qa_pixels.py --data outputs/data/driving_qa_tiny_v2

``--stage1 RUN`` adds a stage-1 run's own test accuracy (its ``eval_results.json``) to the
table. Every kind of a row is trained at once on its image (one forward, one loss per kind),
so the CNN sees each image's answers together, as no language model is asked to.

``--tokens BASE`` (repeatable: a random tiny base, a stage-1 model) adds a linear probe of
the image tokens that Qwen3-VL's vision tower hands its language model: a logistic regression
on the tokens flattened over the token grid (standardised; its L2 penalty chosen on the
validation split), and of their mean over the grid, which is all that a reader attending to
every token alike gets. It tells whether the image tokens hold an answer that the language
model does not read out, and whether reading it needs to look in one place::

    .venv/bin/python benchmarks/bench_qa_pixels.py --data outputs/data/driving_qa_tiny_v2 \
        --tokens outputs/tiny_base --tokens outputs/qa_tiny/model --stage1 outputs/qa_tiny
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

from read_vla.data.driving_qa import ANSWERS, GATED_KINDS
from read_vla.data.qa_builder import load_driving_qa

PROBE_PENALTIES = (1e-3, 1e-2, 1e-1)  # L2 penalties of the image-token probe, chosen on validation
PROBE_ROWS = 3000  # train rows the image-token probe is fitted on


def image_arrays(dataset, kinds) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """``(N, 3, H, W)`` uint8 images and, per kind, ``(N,)`` answer indices (-1: not asked)."""
    images, labels = [], {kind: [] for kind in kinds}
    for row in dataset:
        images.append(np.asarray(row["image"].convert("RGB"), dtype=np.uint8))
        asked = dict(zip(row["kinds"], row["answers"]))
        for kind in kinds:
            labels[kind].append(ANSWERS[kind].index(asked[kind]) if kind in asked else -1)
    if len({image.shape for image in images}) != 1:
        raise SystemExit("bench_qa_pixels: the split's images differ in size; resize them first")
    pixels = torch.from_numpy(np.stack(images)).permute(0, 3, 1, 2).contiguous()
    return pixels, {kind: torch.tensor(values) for kind, values in labels.items()}


class PixelCNN(nn.Module):
    """Stride-2 stem, four conv-BN-ReLU-pool blocks, a 2 x 4 pooled grid, one linear head per kind."""

    def __init__(self, kinds, width: int = 32):
        super().__init__()

        def block(c_in: int, c_out: int) -> nn.Sequential:
            return nn.Sequential(
                nn.Conv2d(c_in, c_out, 3, padding=1), nn.BatchNorm2d(c_out), nn.ReLU(), nn.MaxPool2d(2)
            )

        self.body = nn.Sequential(
            nn.Conv2d(3, 24, 5, stride=2, padding=2),
            nn.ReLU(),
            block(24, width),
            block(width, width),
            block(width, 2 * width),
            nn.AdaptiveAvgPool2d((2, 4)),
            nn.Flatten(),
            nn.Linear(16 * width, 128),
            nn.ReLU(),
        )
        self.heads = nn.ModuleDict({kind: nn.Linear(128, len(ANSWERS[kind])) for kind in kinds})

    def forward(self, pixels: torch.Tensor) -> dict[str, torch.Tensor]:
        features = self.body(pixels.float() / 255.0 - 0.5)
        return {kind: head(features) for kind, head in self.heads.items()}


def accuracy(model: PixelCNN, pixels, labels, batch: int = 256) -> dict[str, float]:
    model.eval()
    with torch.no_grad():
        logits = [model(pixels[i : i + batch]) for i in range(0, len(pixels), batch)]
    model.train()
    out = {}
    for kind, answers in labels.items():
        predicted = torch.cat([chunk[kind] for chunk in logits]).argmax(1)
        asked = answers >= 0
        out[kind] = (
            float((predicted[asked] == answers[asked]).float().mean()) if asked.any() else float("nan")
        )
    return out


def image_tokens(base: str, dataset, limit: int, pooled: bool = False, batch: int = 64) -> np.ndarray:
    """``(N, T * D)`` the image tokens of ``base``'s vision tower for the first ``limit`` rows, flattened
    (``pooled``: ``(N, D)``, their mean, what a reader that attends to every token alike gets)."""
    from transformers import AutoProcessor, Qwen3VLForConditionalGeneration

    model = Qwen3VLForConditionalGeneration.from_pretrained(base).eval()
    processor = AutoProcessor.from_pretrained(base)
    rows = dataset.select(range(min(limit, len(dataset))))
    out = []
    for begin in range(0, len(rows), batch):
        images = [image.convert("RGB") for image in rows[begin : begin + batch]["image"]]
        inputs = processor.image_processor(images=images, return_tensors="pt")
        with torch.no_grad():
            tokens = model.model.get_image_features(inputs["pixel_values"], inputs["image_grid_thw"])
        tokens = tokens.pooler_output if hasattr(tokens, "pooler_output") else tokens[0]
        out += [(t.mean(0) if pooled else t.reshape(-1)).numpy() for t in tokens]
    if len({len(t) for t in out}) != 1:
        raise SystemExit("bench_qa_pixels: the images give different numbers of tokens; resize them first")
    return np.stack(out)


def fit_logistic(x: torch.Tensor, y: torch.Tensor, classes: int, penalty: float) -> nn.Linear:
    """A logistic regression of ``y`` on ``x`` with an L2 penalty on its weights (L-BFGS)."""
    linear = nn.Linear(x.shape[1], classes)
    optimizer = torch.optim.LBFGS(linear.parameters(), max_iter=300)

    def closure():
        optimizer.zero_grad()
        loss = nn.functional.cross_entropy(linear(x), y) + penalty * linear.weight.square().sum()
        loss.backward()
        return loss

    optimizer.step(closure)
    return linear


def linear_probe(train, train_labels, validation, validation_labels, test, test_labels) -> dict[str, float]:
    """Per kind, the test accuracy of the logistic regression whose L2 penalty is best on validation."""
    mean, scale = train.mean(0), train.std(0) + 1e-6
    train, validation, test = (
        torch.tensor((x - mean) / scale, dtype=torch.float32) for x in (train, validation, test)
    )
    out = {}
    for kind, labels in train_labels.items():
        asked = labels >= 0
        best = (-1.0, float("nan"))
        for penalty in PROBE_PENALTIES:
            linear = fit_logistic(train[asked], labels[asked], len(ANSWERS[kind]), penalty)
            with torch.no_grad():
                scores = []
                for x, y in ((validation, validation_labels[kind]), (test, test_labels[kind])):
                    kept = y >= 0
                    scores.append(float((linear(x[kept]).argmax(1) == y[kept]).float().mean()))
            if scores[0] > best[0]:
                best = tuple(scores)
        out[kind] = best[1]
    return out


def majority(train_labels, test_labels) -> dict[str, float]:
    out = {}
    for kind, train in train_labels.items():
        common = int(torch.mode(train[train >= 0]).values)
        test = test_labels[kind][test_labels[kind] >= 0]
        out[kind] = float((test == common).float().mean()) if len(test) else float("nan")
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--data", required=True, help="driving-QA dataset folder (build_driving_qa's output)")
    parser.add_argument("--kinds", default=",".join(GATED_KINDS), help="question kinds, comma-separated")
    parser.add_argument("--steps", type=int, default=1500, help="optimizer steps")
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--lr", type=float, default=2e-3)
    parser.add_argument("--every", type=int, default=250, help="steps between test-split reports")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    parser.add_argument(
        "--tokens", action="append", default=[], help="a Qwen3-VL folder whose image tokens to probe"
    )
    parser.add_argument("--skip-cnn", action="store_true", help="only the image-token probes")
    parser.add_argument(
        "--stage1", default=None, help="a stage-1 run folder whose eval_results.json to show beside"
    )
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    kinds = [kind.strip() for kind in args.kinds.split(",") if kind.strip()]
    unknown = [kind for kind in kinds if kind not in ANSWERS]
    if unknown:
        raise SystemExit(
            f"bench_qa_pixels: unknown kind(s) {', '.join(unknown)}; choose from {', '.join(ANSWERS)}"
        )
    torch.manual_seed(args.seed)
    splits = load_driving_qa(args.data)
    start = time.perf_counter()
    train_pixels, train_labels = image_arrays(splits["train"], kinds)
    test_pixels, test_labels = image_arrays(splits["test"], kinds)
    print(
        f"{len(train_pixels)} train and {len(test_pixels)} test images of {tuple(train_pixels.shape[2:])} pixels"
    )
    probes = {}
    if args.tokens:
        validation_labels = image_arrays(splits["validation"], kinds)[1]
        train_rows = splits["train"].select(range(min(PROBE_ROWS, len(splits["train"]))))
        for base in args.tokens:
            for pooled in (False, True):
                name = f"tokens of {base}" + (", mean-pooled" if pooled else "")
                probes[name] = linear_probe(
                    image_tokens(base, train_rows, PROBE_ROWS, pooled),
                    {k: v[: len(train_rows)] for k, v in train_labels.items()},
                    image_tokens(base, splits["validation"], len(splits["validation"]), pooled),
                    validation_labels,
                    image_tokens(base, splits["test"], len(splits["test"]), pooled),
                    test_labels,
                )
                print(f"probe of the {name}: " + ", ".join(f"{k} {v:.3f}" for k, v in probes[name].items()))
    model = PixelCNN(kinds)
    optimizer = torch.optim.AdamW(model.parameters(), args.lr, weight_decay=1e-4)
    generator = torch.Generator().manual_seed(args.seed)
    result = {}
    for step in range(1, 0 if args.skip_cnn else args.steps + 1):
        index = torch.randint(0, len(train_pixels), (args.batch_size,), generator=generator)
        logits = model(train_pixels[index])
        loss = sum(
            nn.functional.cross_entropy(logits[kind][asked], answers[asked])
            for kind in kinds
            if (asked := (answers := train_labels[kind][index]) >= 0).any()
        )
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        if step % args.every == 0 or step == args.steps:
            result = accuracy(model, test_pixels, test_labels)
            shown = ", ".join(f"{kind} {value:.3f}" for kind, value in result.items())
            print(f"step {step} ({time.perf_counter() - start:.0f} s): {shown}", flush=True)
    baseline = majority(train_labels, test_labels)
    stage1 = {}
    if args.stage1:
        path = Path(args.stage1) / "eval_results.json"
        stage1 = {kind: entry["accuracy"] for kind, entry in json.loads(path.read_text())["kinds"].items()}
    columns = {} if args.skip_cnn else {f"pixel CNN ({args.steps} steps)": result}
    columns.update(probes)
    if stage1:
        columns["stage 1 answers"] = stage1
    print("\nheld-out (test split) accuracy, each beside the commonest answer of the train split (majority):")
    print("| kind | questions | majority | " + " | ".join(columns) + " |")
    print("| --- | ---: | ---: | " + " | ".join("---:" for _ in columns) + " |")
    for kind in kinds:
        count = int((test_labels[kind] >= 0).sum())
        cells = [
            f"{c.get(kind, float('nan')):.3f} ({c.get(kind, float('nan')) / baseline[kind]:.2f}x)"
            for c in columns.values()
        ]
        print(f"| {kind} | {count} | {baseline[kind]:.3f} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
