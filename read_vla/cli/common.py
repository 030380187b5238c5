"""What ``read-vla evaluate`` and ``read-vla refine`` share: their options and their checks,
loading the split and the planner.

Both then call the library's one entry point, ``read_vla.eval.evaluate_checkpoint``; heavy
imports happen inside the functions so ``read-vla --help`` stays fast.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from read_vla.errors import CLIError


class _RenamedVersion(argparse.Action):
    """``--version`` of a subcommand: renamed, because ``read-vla --version`` is the program's."""

    def __call__(self, parser, namespace, values, option_string=None):
        parser.error(
            "--version is now --pdm-version (v1 or v2, the PDM score); "
            "read-vla --version prints the program's version"
        )


def add_pdm_version(p, help_text: str) -> None:
    p.add_argument("--pdm-version", dest="version", choices=("v1", "v2"), default="v1", help=help_text)
    p.add_argument("--version", nargs="?", action=_RenamedVersion, help=argparse.SUPPRESS)


def add_threshold(p) -> None:
    threshold = p.add_mutually_exclusive_group()
    threshold.add_argument(
        "--rho", type=float, default=None, help="refine plans whose mean risk exceeds this (default: 0.1)"
    )
    threshold.add_argument(
        "--rho-quantile",
        type=float,
        default=None,
        metavar="Q",
        help="refine plans whose mean risk exceeds the Q-quantile of their scene's own field "
        "(a threshold relative to the field's scale, for learned fields whose floor is not 0)",
    )


# ---------------------------------------------------------------------------- checks
def check_positive(value, name: str, allow_none: bool = False, minimum: int = 1) -> None:
    if value is None and allow_none:
        return
    if value is None or value < minimum:
        raise CLIError(f"{name} must be an integer >= {minimum}, got {value}")


def refine_config(rho, rho_quantile=None):
    from read_vla.refine import RefineConfig

    flag = "--rho-quantile" if rho_quantile is not None else "--rho"
    settings = {"rho": rho} if rho is not None else {}
    if rho_quantile is not None:
        settings["rho_quantile"] = rho_quantile
    try:
        return RefineConfig(**settings)
    except ValueError as error:
        raise CLIError(f"{flag}: {error}") from None


def threshold_text(refine) -> str:
    if refine.rho_quantile is not None:
        return f"mean risk > the {refine.rho_quantile:g}-quantile of the scene's field"
    return f"mean risk > rho = {refine.rho:g}"


def check_model(path, flag: str = "--model") -> Path | None:
    if path is None:
        return None
    path = Path(path)
    if not (path / "config.json").is_file():
        raise CLIError(f"{flag} {path}: not a planner checkpoint (no config.json)")
    return path


def load_split(data, split: str | None):
    """``(dataset, split name)``; without ``split``: ``test``, or the dataset's only split."""
    from read_vla.data.io import load_scenes

    try:
        if split is None:
            splits, _ = load_scenes(data)
            if "test" in splits:
                split = "test"
            elif len(splits) == 1:
                split = next(iter(splits))
            else:
                raise CLIError(f"{data} has no split 'test'; it has {', '.join(splits)}: pass --split NAME")
            dataset = splits[split]
        else:
            dataset, _ = load_scenes(data, split)
    except KeyError as error:  # the message names the splits there are
        raise CLIError(str(error.args[0]) if error.args else str(error)) from None
    except (FileNotFoundError, NotADirectoryError, ValueError) as error:
        raise CLIError(str(error).splitlines()[0]) from None
    if len(dataset) == 0:
        raise CLIError(f"split {split!r} of {data} is empty")
    return dataset, split


def load_planner(checkpoint: Path, device: str, base):
    """``read_vla.planner.Planner`` of a checked ``--model`` folder; a load error is one line."""
    from read_vla.planner import Planner

    try:
        return Planner.from_pretrained(checkpoint, device=device, base_model_name_or_path=base)
    except (FileNotFoundError, ValueError, OSError) as error:
        raise CLIError(f"{checkpoint}: {str(error).splitlines()[0]}") from None
