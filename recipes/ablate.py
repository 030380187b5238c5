"""Run the paper's ablations: every variant trained alike, scored on the same held-out scenes.

    python recipes/ablate.py --suite paper --seeds 3 --out outputs/ablation
    python recipes/ablate.py --suite paper --seeds 3 --out outputs/ablation --resume      # continue
    python recipes/ablate.py --suite paper --out outputs/ablation --variant no_field --seed 1  # one run
    python recipes/ablate.py --suite paper --out outputs/ablation --variant=-agent --seed 0    # names with a dash
    python recipes/ablate.py --suite paper --seeds 3 --out outputs/ablation --report-only
    python recipes/ablate.py --suite quick --out /tmp/ablation                          # a smoke test

Every training variant runs ``recipes/train_vla.py`` on the same preset (default: the tiny
demo) with the same data, steps, batch and seeds; only the variant's settings differ. Seed
``s`` sets both the data order (``seed``) and the heads' and placeholder rows' initialisation
(``model.config.init_seed``). Each finished model is then scored as ``read-vla evaluate`` scores
it (``read_vla.eval.evaluate_checkpoint``) on the preset's test split (PDMS and its sub-scores,
ADE/FDE, collision and off-road rates), and the recipe's own final evaluation adds the input
checks (image sensitivity, command following, field AUROCs). Inference-time rows (``+refine``, ``+field_select``) reuse the
``read`` checkpoints; ``--rho`` or ``--rho-quantile`` sets ``+refine``'s threshold (to rescore
finished runs at another one, delete their ``runs/read/seed-<s>/evaluate/`` folders and pass
``--resume``: nothing is retrained).

Writes, under ``--out``:

    runs/<variant>/seed-<s>/     the recipe's output folder (model/, eval_results.json, logs)
    runs/<variant>/seed-<s>/evaluate/   eval_results.json and scores.csv, as read-vla evaluate writes them
    ablation.json                every metric per variant and seed, means, 95% intervals, and
                                 the paired differences against ``read``
    ablation.md                  the same as tables, the paper's rows beside ours
    ablation.png                 PDMS and collision rate per variant with their intervals

Intervals: with two or more seeds, Student-t intervals over the seeds (for the paired
differences: over the per-seed differences, same seed, same scenes); with one seed, over the
scenes (the scene-to-scene spread only, which ignores training noise). A finished
variant/seed is skipped; an interrupted one resumes from its newest checkpoint.
"""

from __future__ import annotations

import argparse
import math
import os
import shlex
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from read_vla.errors import ReadVLAError
from read_vla.eval.ablation import (
    PAPER_COLUMNS,
    baseline_rows,
    format_markdown,
    read_json,
    run_metrics,
    summarize_variant,
)
from read_vla.files import write_text_atomic
from read_vla.viz.ablation import plot_ablation

RECIPE = Path(__file__).resolve().parent / "train_vla.py"
DEFAULT_CONFIG = Path(__file__).resolve().parent / "configs" / "tiny.yaml"
FIELD_TERMS = ("ndr", "agent", "reg", "gt", "res")
PAPER_REG = 0.5  # the paper's lambda_r, the value the preset's own sparsity weight stands for


class AblationError(ReadVLAError):
    """A problem with the command line, a run or the output folder; printed as one line."""


# ---------------------------------------------------------------------------- variants
@dataclass(frozen=True)
class Variant:
    """One row of the ablation table.

    ``settings(config)`` returns the recipe's ``--set`` items given the preset's resolved
    model settings (so relative weights can follow the preset). Inference rows have
    ``base`` (the trained variant whose checkpoints they evaluate) and ``planner`` (the row of
    the evaluation to read); ``same_as`` names a variant with identical settings whose
    runs are reported again instead of retrained.
    """

    name: str
    description: str
    settings: Callable[[dict], list[str]] = lambda model: []
    paper: dict | None = None  # the paper's row: table, PDMS, NC, DAC, EP, TTC (percent)
    base: str | None = None
    planner: str = "model"
    same_as: str | None = None

    @property
    def trains(self) -> bool:
        return self.base is None and self.same_as is None


def _paper(table: str, pdms, nc, dac, ep, ttc) -> dict:
    values = dict(zip(PAPER_COLUMNS, (pdms, nc, dac, ep, ttc)))
    return {"table": table, **{k: v / 100.0 for k, v in values.items()}}


def _without(term: str) -> Callable[[dict], list[str]]:
    return lambda model: [f"model.config.field_weight_{term}=0.0"]


def _lambda_r(value: float) -> Callable[[dict], list[str]]:
    # The preset's sparsity weight plays the paper's 0.5; the others scale with it.
    return lambda model: [f"model.config.field_weight_reg={model['field_weight_reg'] * value / PAPER_REG:g}"]


def _rule_based_target(model: dict) -> list[str]:
    # The same decoder regresses the rule-based field's grid values instead of the five
    # constraints, weighted like the preset's heaviest cell constraint.
    weight = max(model[f"field_weight_{t}"] for t in ("ndr", "agent"))
    return [f"model.config.field_weight_{t}=0.0" for t in FIELD_TERMS] + [
        f"model.config.field_weight_dense={weight:g}"
    ]


READ_PAPER = _paper("Tables 3-5 (READ, full)", 90.02, 98.95, 97.21, 83.75, 96.36)
VARIANTS = {
    v.name: v
    for v in (
        Variant("read", "all five constraints (the preset as it is)", paper=READ_PAPER),
        Variant(
            "no_field",
            "beta = 0: no field decoder, no field loss",
            lambda model: ["model.config.beta_field=0.0"],
            paper=_paper("Table 1 (Drive-JEPA planner without READ)", 89.1, 98.7, 96.7, 83.2, 95.4),
        ),
        Variant(
            "-ndr",
            "without the non-drivable constraint",
            _without("ndr"),
            _paper("Table 3", 89.57, 98.91, 96.95, 83.41, 96.06),
        ),
        Variant(
            "-agent",
            "without the future-agent constraint",
            _without("agent"),
            _paper("Table 3", 89.71, 98.85, 97.25, 83.69, 95.76),
        ),
        Variant(
            "-reg",
            "without the sparsity prior",
            _without("reg"),
            _paper("Table 3", 89.80, 98.95, 97.06, 83.70, 96.17),
        ),
        Variant(
            "-gt",
            "without the expert-path constraint",
            _without("gt"),
            _paper("Table 3", 89.62, 98.95, 96.97, 83.59, 95.92),
        ),
        Variant(
            "-res",
            "without the kinematic-residual constraint",
            _without("res"),
            _paper("Table 3", 89.73, 98.93, 97.07, 83.61, 96.07),
        ),
        Variant(
            "lambda_r=0.1",
            "sparsity weight at 0.1 / 0.5 of the preset's",
            _lambda_r(0.1),
            _paper("Table 4", 89.29, 98.86, 96.72, 83.22, 95.92),
        ),
        Variant(
            "lambda_r=0.5",
            "the preset's own sparsity weight (the runs of read)",
            paper=_paper("Table 4", 90.02, 98.95, 97.21, 83.75, 96.36),
            same_as="read",
        ),
        Variant(
            "lambda_r=1.0",
            "sparsity weight at 1.0 / 0.5 of the preset's",
            _lambda_r(1.0),
            _paper("Table 4", 89.66, 98.88, 97.04, 83.59, 96.00),
        ),
        Variant(
            "rule_based_target",
            "the decoder regresses the rule-based field instead of the constraints",
            _rule_based_target,
            _paper("Table 5 (rule-based field)", 89.49, 98.91, 96.91, 83.56, 95.80),
        ),
        Variant(
            "+refine",
            "read's plans refined on its own field (read_vla.refine)",
            base="read",
            planner="model+refine",
        ),
        Variant(
            "+field_select",
            "read's lowest-risk proposal among those scored near the best (read_vla.selection)",
            base="read",
            planner="model+field_select",
        ),
    )
}


@dataclass(frozen=True)
class Suite:
    variants: tuple[str, ...]
    seeds: int  # default seed count
    settings: tuple[str, ...] = ()  # recipe --set items applied before the user's own


SUITES = {
    "paper": Suite(tuple(VARIANTS), 3),
    "quick": Suite(("read", "no_field", "+refine", "+field_select"), 1, ("train.max_steps=20",)),
}
# Every run: no periodic validation, no PDM in the recipe (Ablation.evaluate scores it).
RUN_SETTINGS = ("eval.every_steps=0", "eval.pdm=false")


# ---------------------------------------------------------------------------- one run
@dataclass
class Run:
    variant: str
    seed: int
    folder: Path

    @property
    def evaluation(self) -> Path:
        return self.folder / "evaluate"

    @property
    def record(self) -> Path:
        return self.folder / "ablation_run.json"

    def finished(self) -> bool:
        return self.record.is_file() and (self.evaluation / "eval_results.json").is_file()

    def trained(self) -> bool:
        return (self.folder / "model" / "config.json").is_file() and (
            self.folder / "eval_results.json"
        ).is_file()


class Ablation:
    def __init__(self, args: argparse.Namespace) -> None:
        from read_vla.training.config import load_config

        self.args = args
        self.out = Path(args.out)
        self.suite = SUITES[args.suite]
        self.user_settings = list(args.set)
        base = [*self.suite.settings, *RUN_SETTINGS, *self.user_settings]
        try:
            self.config = load_config(args.config, base)
        except Exception as error:  # the recipe's own config errors, one line
            raise AblationError(f"--config/--set: {str(error).splitlines()[0]}") from None
        self.model_settings = dict(self.config.model.config)
        defaults = _model_defaults()
        for name in (*(f"field_weight_{t}" for t in FIELD_TERMS), "field_weight_dense"):
            self.model_settings.setdefault(name, defaults[name])
        names = list(self.suite.variants)
        if args.variant:
            unknown = [v for v in args.variant if v not in names]
            if unknown:
                raise AblationError(
                    f"--variant {unknown[0]!r} is not in suite {args.suite!r}; it has {', '.join(names)}"
                )
            names = args.variant
        queries = self.model_settings.get("num_queries", defaults["num_queries"])
        if "+field_select" in names and queries < 2:
            print(
                f"note: leaving out +field_select: the preset plans with num_queries = {queries}, so there is "
                "nothing to choose from (pass --set model.config.num_queries=3 to include it)"
            )
            names = [n for n in names if n != "+field_select"]
        self.variants = [VARIANTS[n] for n in names]
        seeds = args.seeds if args.seeds is not None else self.suite.seeds
        self.seeds = [args.seed] if args.seed is not None else list(range(seeds))

    # ------------------------------------------------------------------ runs
    def run_for(self, variant: Variant, seed: int) -> Run:
        owner = variant.base or variant.same_as or variant.name
        return Run(owner, seed, self.out / "runs" / _safe(owner) / f"seed-{seed}")

    def training_runs(self) -> list[Run]:
        """The (variant, seed) runs the selected rows need, each once: every variant of the
        first seed in suite order, then the next seed (a whole table comes early)."""
        seen, runs = set(), []
        for seed in self.seeds:
            for variant in self.variants:
                run = self.run_for(variant, seed)
                if (run.variant, seed) not in seen:
                    seen.add((run.variant, seed))
                    runs.append(run)
        return runs

    def settings_for(self, run: Run) -> list[str]:
        """The recipe's ``--set`` items of ``run``. The user's settings change the preset, so
        each variant's own settings come after them (``--set model.config.beta_field=0.15``
        moves ``read`` and keeps ``no_field`` at 0), and the suite's seed comes last."""
        variant = VARIANTS[run.variant]
        return [
            *self.suite.settings,
            *RUN_SETTINGS,
            *self.user_settings,
            *variant.settings(self.model_settings),
            f"seed={run.seed}",
            f"model.config.init_seed={run.seed}",
        ]

    def needs(self, run: Run) -> tuple[bool, bool]:
        """Whether ``run``'s evaluation adds ``--refine`` and ``--field-select``."""
        planners = {v.planner for v in self.variants if (v.base or v.same_as or v.name) == run.variant}
        return "model+refine" in planners, "model+field_select" in planners

    def train(self, run: Run, index: int, total: int) -> float:
        run.folder.mkdir(parents=True, exist_ok=True)
        command = [
            *shlex.split(self.args.launcher),
            str(RECIPE),
            "--config",
            str(self.args.config),
            "--output-dir",
            str(run.folder),
            "--resume",
            "auto",
        ]
        for item in self.settings_for(run):
            command += ["--set", item]
        log = run.folder / "train.log"
        print(f"[{index}/{total}] {run.variant} seed {run.seed}: training (log: {log})", flush=True)
        started = time.perf_counter()
        with open(log, "a") as file:
            file.write(f"$ {shlex.join(command)}\n")
            file.flush()
            env = {**os.environ, "TQDM_MININTERVAL": "30"}
            result = subprocess.run(command, stdout=file, stderr=subprocess.STDOUT, env=env)
        seconds = time.perf_counter() - started
        if result.returncode != 0:
            tail = log.read_text().strip().splitlines()[-1:] or ["(no output)"]
            raise AblationError(
                f"{run.variant} seed {run.seed}: training exited with status {result.returncode} "
                f"({tail[0].strip()}); see {log}; rerun with --resume to continue"
            )
        if not run.trained():
            raise AblationError(
                f"{run.variant} seed {run.seed}: training finished without {run.folder}/model and "
                f"eval_results.json (is checkpoint.export_final off, or the test split empty?); see {log}"
            )
        return seconds

    def evaluate(self, run: Run) -> float:
        """Score ``run``'s model on the test split as ``read-vla evaluate`` does (PDMS and its
        sub-scores, ADE/FDE, rates; ``+refine`` and ``+field_select`` where the rows need them)
        and write its ``eval_results.json`` and ``scores.csv`` into ``run.evaluation``."""
        from read_vla.data.io import load_scenes
        from read_vla.eval import evaluate_checkpoint
        from read_vla.planner import Planner

        refine, select = self.needs(run)
        baselines = ("constant_velocity", "constant_acceleration") if run.variant == "read" else ()
        data, split, model = self.config.data.path, self.config.data.test_split, run.folder / "model"
        started = time.perf_counter()
        try:
            dataset, _ = load_scenes(data, split)
            report = evaluate_checkpoint(
                Planner.from_pretrained(model, device="cpu"),
                dataset,
                limit=self.config.eval.test_scenes or None,
                baselines=baselines,
                refine=_refine_config(self.args) if refine else None,
                select_margin=self.args.select_margin if select else None,
                num_proc=self.args.num_proc,
            )
        except (KeyError, OSError, ValueError) as error:
            message = str(error.args[0] if isinstance(error, KeyError) and error.args else error)
            raise AblationError(
                f"{run.variant} seed {run.seed}: scoring {model} failed ({message.splitlines()[0]})"
            ) from None
        print(report.table(), flush=True)
        run.evaluation.mkdir(parents=True, exist_ok=True)
        report.write_csv(run.evaluation / "scores.csv")
        # Last: a run counts as finished once its eval_results.json is there.
        report.write_json(run.evaluation / "eval_results.json", data=str(data), split=split, model=str(model))
        return time.perf_counter() - started

    def execute(self) -> None:
        runs = self.training_runs()
        done = [r for r in runs if r.finished()]
        started = [r for r in runs if r.folder.exists() and not r.finished()]
        if (done or started) and not (self.args.resume or self.args.variant):
            raise AblationError(
                f"{self.out} already holds {len(done)} finished and {len(started)} unfinished runs of "
                "this suite; pass --resume to continue them (finished runs are skipped)"
            )
        wanted = _requested_threshold(self.args)
        for run in done:
            used = _used_threshold(run)
            if self.needs(run)[0] and used is not None and used != wanted:
                raise AblationError(
                    f"{run.evaluation} was scored with {_threshold_text(used)}, not the asked-for "
                    f"{_threshold_text(wanted)}; delete that folder and pass --resume to rescore it "
                    "(nothing is retrained), or ask for the threshold it used"
                )
        todo = [r for r in runs if not r.finished()]
        for n, run in enumerate(todo, 1):
            train_seconds = 0.0 if run.trained() else self.train(run, n, len(todo))
            print(f"[{n}/{len(todo)}] {run.variant} seed {run.seed}: scoring", flush=True)
            eval_seconds = self.evaluate(run)
            previous = read_json(run.record) or {}
            record = {
                "variant": run.variant,
                "seed": run.seed,
                "settings": self.settings_for(run),
                "train_seconds": previous.get("train_seconds", 0.0) + train_seconds,
                "evaluate_seconds": eval_seconds,
            }
            _write_json(run.record, record)

    # ------------------------------------------------------------------ report
    def collect(self) -> dict:
        rows, missing = {}, []
        reference = {}
        for variant in self.variants:
            seeds = {}
            for seed in self.seeds:
                run = self.run_for(variant, seed)
                if not run.finished():
                    missing.append(f"{variant.name} seed {seed}")
                    continue
                metrics, per_scene = run_metrics(run.folder, variant.planner)
                seeds[seed] = {"metrics": metrics, "per_scene": per_scene}
            rows[variant.name] = seeds
            if variant.name == "read":
                reference = seeds
        report = {
            "suite": self.args.suite,
            "config": str(self.args.config),
            "settings": [*self.suite.settings, *RUN_SETTINGS, *self.user_settings],
            "seeds": self.seeds,
            "interval": "t over seeds" if len(self.seeds) > 1 else "t over scenes (one seed)",
            "refine_threshold": self.refine_threshold(),
            "missing": missing,
            "variants": {},
        }
        compute = 0.0
        for run in self.training_runs():
            record = read_json(run.record) or {}
            compute += record.get("train_seconds", 0.0) + record.get("evaluate_seconds", 0.0)
        report["compute_seconds"] = compute
        report["steps"] = self.config.train.max_steps
        report["batch"] = (
            self.config.train.per_device_batch_size * self.config.train.gradient_accumulation_steps
        )
        for variant in self.variants:
            entry = {"description": variant.description, "paper": variant.paper}
            reference_seeds = reference if variant.name != "read" else None
            entry.update(summarize_variant(rows[variant.name], len(self.seeds), reference_seeds))
            report["variants"][variant.name] = entry
        baselines = baseline_rows(self.run_for(VARIANTS["read"], self.seeds[0]).folder) if reference else {}
        report["baselines"] = baselines
        report["world"] = self.world()
        return report

    def refine_threshold(self) -> str | None:
        """The threshold ``+refine``'s finished evaluations used, in words (None: none yet)."""
        if "+refine" not in {v.name for v in self.variants}:
            return None
        used = []
        for seed in self.seeds:
            run = self.run_for(VARIANTS["+refine"], seed)
            threshold = _used_threshold(run) if run.finished() else None
            if threshold is not None and threshold not in used:
                used.append(threshold)
        if not used:
            return None
        return " / ".join(_threshold_text(t) for t in used) + (" (differs by seed)" if len(used) > 1 else "")

    def world(self) -> dict | None:
        """How often the test scenes put a hazard within 2 m of the constant-velocity path."""
        from read_vla.data.io import load_scenes
        from read_vla.eval import scenes_from_dataset
        from read_vla.eval.hazards import hazard_exposure

        try:
            dataset, _ = load_scenes(self.config.data.path, self.config.data.test_split)
        except (KeyError, FileNotFoundError, NotADirectoryError, ValueError):
            return None  # no data yet: nothing has run
        return hazard_exposure(scenes_from_dataset(dataset, self.config.eval.test_scenes))

    def write_report(self) -> dict:
        report = self.collect()
        self.out.mkdir(parents=True, exist_ok=True)
        _write_json(self.out / "ablation.json", report)
        _write_text(self.out / "ablation.md", format_markdown(report))
        if any(v["runs"] for v in report["variants"].values()):
            plot_ablation(report, self.out / "ablation.png")
        return report


def _refine_config(args: argparse.Namespace):
    """``+refine``'s ``RefineConfig``: ``--rho`` or ``--rho-quantile``, else the default threshold."""
    from read_vla.refine import RefineConfig

    if args.rho_quantile is not None:
        return RefineConfig(rho_quantile=args.rho_quantile)
    return RefineConfig(rho=args.rho) if args.rho is not None else RefineConfig()


def _requested_threshold(args: argparse.Namespace) -> tuple[float | None, float | None]:
    """``(rho, rho_quantile)`` that ``+refine`` is asked to use (one of the two is None)."""
    if args.rho_quantile is not None:
        return None, float(args.rho_quantile)
    from read_vla.refine import RefineConfig

    return float(args.rho if args.rho is not None else RefineConfig().rho), None


def _used_threshold(run: Run) -> tuple[float | None, float | None] | None:
    """``(rho, rho_quantile)`` that ``run``'s evaluation refined with (None: it did not refine)."""
    evaluation = read_json(run.evaluation / "eval_results.json") or {}
    if "refinement_field" not in evaluation:
        return None
    rho, quantile = evaluation.get("rho"), evaluation.get("rho_quantile")
    return (None if rho is None else float(rho)), (None if quantile is None else float(quantile))


def _threshold_text(threshold: tuple[float | None, float | None]) -> str:
    rho, quantile = threshold
    if quantile is not None:
        return f"mean risk above the {quantile:g}-quantile of the scene's field"
    return f"mean risk above rho = {rho:g}"


def _model_defaults() -> dict:
    from read_vla.model import ReadVLAConfig

    return ReadVLAConfig().to_dict()


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_.=" else "_" for c in name).replace("+", "plus_")


def _write_text(path: Path, text: str) -> None:
    write_text_atomic(path, text)


def _write_json(path: Path, data) -> None:
    from read_vla.eval import write_eval_results  # atomic, NaN as null

    write_eval_results(data, path)


# ---------------------------------------------------------------------------- command line
def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        description=__doc__.splitlines()[0], formatter_class=argparse.RawTextHelpFormatter
    )
    parser.add_argument(
        "--suite", choices=sorted(SUITES), default="paper", help="which rows (default: paper)"
    )
    parser.add_argument("--config", default=str(DEFAULT_CONFIG), help="training preset (default: tiny)")
    parser.add_argument("--out", required=True, help="folder for the runs and the tables")
    parser.add_argument("--seeds", type=int, default=None, help="seeds 0..N-1 (default: the suite's)")
    parser.add_argument("--variant", action="append", help="run only this variant (repeat); see --list")
    parser.add_argument("--seed", type=int, default=None, help="run only this seed")
    parser.add_argument("--resume", action="store_true", help="continue: skip finished runs, resume the rest")
    parser.add_argument("--report-only", action="store_true", help="write the tables from finished runs")
    parser.add_argument("--list", action="store_true", help="print the suite's variants and exit")
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="change the preset for every run (each variant's own settings and the seed still apply)",
    )
    parser.add_argument(
        "--launcher",
        default=shlex.quote(sys.executable),
        help="command that runs the recipe (default: this Python); e.g. 'accelerate launch "
        "--config_file recipes/accelerate/multi_gpu.yaml'",
    )
    parser.add_argument("--num-proc", type=int, default=2, help="processes of the PDM scorer (default: 2)")
    parser.add_argument(
        "--select-margin", type=float, default=0.1, help="score-probability margin of +field_select (0.1)"
    )
    threshold = parser.add_mutually_exclusive_group()
    threshold.add_argument(
        "--rho",
        type=float,
        default=None,
        help="+refine: refine above this mean risk (default: read_vla.refine's, 0.1)",
    )
    threshold.add_argument(
        "--rho-quantile",
        type=float,
        default=None,
        metavar="Q",
        help="+refine: refine above the Q-quantile of the scene's own field instead",
    )
    args = parser.parse_args(argv)
    if args.rho_quantile is not None and not 0.0 <= args.rho_quantile <= 1.0:
        parser.error(f"--rho-quantile must lie in [0, 1], got {args.rho_quantile}")
    if args.rho is not None and not math.isfinite(args.rho):
        parser.error(f"--rho must be a finite number, got {args.rho}")
    for name in ("seeds", "num_proc"):
        value = getattr(args, name)
        if value is not None and value < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1, got {value}")
    if args.seed is not None and args.seed < 0:
        parser.error(f"--seed must be >= 0, got {args.seed}")
    if not 0.0 <= args.select_margin <= 1.0:
        parser.error(f"--select-margin must lie in [0, 1], got {args.select_margin}")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        ablation = Ablation(args)
        if args.list:
            for variant in ablation.variants:
                extra = " ".join(
                    VARIANTS[ablation.run_for(variant, 0).variant].settings(ablation.model_settings)
                )
                print(f"{variant.name:20s} {variant.description}" + (f"  [{extra}]" if extra else ""))
            return 0
        if not args.report_only:
            ablation.execute()
        report = ablation.write_report()
    except ReadVLAError as error:  # AblationError, and the report's AblationReportError
        print(f"ablate.py: error: {error}", file=sys.stderr)
        return 2
    print(format_markdown(report))
    print(f"wrote {ablation.out}/ablation.md, ablation.json and ablation.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
