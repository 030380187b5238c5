"""Data pipeline speed against what training consumes.

    python benchmarks/bench_data.py [--scenes 200] [--dataset-scenes 256] [--batches 30] [--train-steps 5]

Prints, side by side:

1. synthetic scenes per second on one core (``make_scene`` including the PNG encode the
   builder does);
2. collated samples per second from a ``torch.utils.data.DataLoader`` with 2 workers over
   a synthetic dataset at the default image size;
3. samples per second one training step of the ``tiny`` preset consumes (forward, backward
   and AdamW step of ``ReadVLAForPlanning`` on the tiny random Qwen3-VL), and the ratio of
   (2) to (3): above 1 the data keeps up with training;
4. the end-to-end rate of the same training loop fed by that DataLoader, where workers and
   training share the cores.
"""

from __future__ import annotations

import argparse
import io
import tempfile
import time
from pathlib import Path

import torch
import yaml

REPO = Path(__file__).resolve().parents[1]


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=200, help="scenes for the generation rate")
    parser.add_argument("--dataset-scenes", type=int, default=256, help="scenes in the collation dataset")
    parser.add_argument("--batches", type=int, default=30, help="batches timed from the DataLoader")
    parser.add_argument("--train-steps", type=int, default=5, help="training steps timed (after one warm-up)")
    parser.add_argument("--workers", type=int, default=2, help="DataLoader worker processes")
    parser.add_argument(
        "--preset", default=str(REPO / "recipes" / "configs" / "tiny.yaml"), help="training preset"
    )
    return parser.parse_args()


# ---------------------------------------------------------------------------- generation
def scenes_per_second(count: int) -> float:
    from read_vla.data.synthetic import make_scene

    make_scene(10_000)  # warm caches and lazy imports
    start = time.perf_counter()
    for seed in range(count):
        row = make_scene(seed)
        buffer = io.BytesIO()
        row["image"].save(buffer, format="PNG", compress_level=1)  # what the builder stores
    return count / (time.perf_counter() - start)


# ---------------------------------------------------------------------------- collation
def make_loader(dataset, collator, batch_size: int, workers: int):
    return torch.utils.data.DataLoader(
        dataset,
        batch_size=batch_size,
        shuffle=True,
        num_workers=workers,
        collate_fn=collator,
        persistent_workers=workers > 0,
        generator=torch.Generator().manual_seed(0),
    )


def collated_per_second(loader, batches: int, batch_size: int) -> float:
    iterator = iter(loader)
    next(iterator)  # worker start-up is paid once per epoch, not per batch
    start = time.perf_counter()
    done = 0
    while done < batches:
        try:
            next(iterator)
        except StopIteration:
            iterator = iter(loader)
            continue
        done += 1
    return batches * batch_size / (time.perf_counter() - start)


# ---------------------------------------------------------------------------- training step
def tiny_planner(base: Path, preset: dict, statistics):
    from read_vla.model import ReadVLAConfig, ReadVLAForPlanning

    config = ReadVLAConfig(**preset["model"].get("config", {}))
    return ReadVLAForPlanning.from_base(base, config, statistics=statistics.to_dict())


def train_per_second(model, batches, lr: float, batch_size: int) -> float:
    optimizer = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=lr)
    model.train()
    count = 0
    start = None
    for index, batch in enumerate(batches):
        loss = model(**batch).loss
        loss.backward()
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
        if index == 0:  # first step allocates optimizer state
            start = time.perf_counter()
        else:
            count += 1
    return count * batch_size / (time.perf_counter() - start)


def cycle(loader, count: int):
    produced = 0
    while True:
        for batch in loader:
            yield batch
            produced += 1
            if produced == count:
                return


# ---------------------------------------------------------------------------- main
def main() -> None:
    args = parse_args()
    from read_vla.data.builders import build_synthetic
    from read_vla.data.collator import ReadVLACollator
    from read_vla.data.io import load_scenes
    from read_vla.testing import make_tiny_base

    preset = yaml.safe_load(Path(args.preset).read_text())
    batch_size = int(preset["train"]["per_device_batch_size"])
    lr = float(preset.get("optim", {}).get("lr", 1e-3))

    generation = scenes_per_second(args.scenes)
    print(f"synthetic scenes (make_scene + PNG), 1 core: {generation:8.1f} scenes/s")

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        build_synthetic(
            tmp / "data", args.dataset_scenes, seed=0, val_fraction=0.0, test_fraction=0.0, progress=False
        )
        train, statistics = load_scenes(tmp / "data", "train")
        base = make_tiny_base(tmp / "tiny_base")
        model = tiny_planner(base, preset, statistics)
        collator = ReadVLACollator(model.processor, model.config.num_risk_tokens, model.config.num_queries)
        image = train[0]["image"]
        loader = make_loader(train, collator, batch_size, args.workers)
        collation = collated_per_second(loader, args.batches, batch_size)
        print(
            f"collated samples, DataLoader({args.workers} workers), {image.width}x{image.height} images: "
            f"{collation:8.1f} samples/s"
        )

        fixed = [collator([train[i] for i in range(j * batch_size, (j + 1) * batch_size)]) for j in range(4)]
        steps = [fixed[i % len(fixed)] for i in range(args.train_steps + 1)]
        training = train_per_second(model, steps, lr, batch_size)
        print(f"tiny preset training step (batch {batch_size}), consumes:    {training:8.1f} samples/s")
        print(f"ratio collated / consumed: {collation / training:.2f}x (above 1: data keeps up)")

        end_to_end = train_per_second(model, cycle(loader, args.train_steps + 1), lr, batch_size)
        print(
            f"end to end, training fed by the DataLoader:          {end_to_end:8.1f} samples/s "
            f"({end_to_end / training:.2f}x of the step alone)"
        )
        del loader


if __name__ == "__main__":
    main()
