"""Hub conventions for saved planners: the model card and the folder upload.

Every ``save_pretrained`` (and ``save_merged``) writes ``README.md`` into the checkpoint: a
model card with Hub metadata (``base_model``, ``library_name``, tags) and, in prose, the base
model, the training mode, the training preset, the dataset and the latest evaluation table.
The preset, dataset and table come from a ``ModelCardInfo``; without one, a checkpoint saved
inside a training run's output folder (the recipe's layout: ``config.yaml`` and
``eval_results.json`` beside ``model/``) picks them up from there.

``push_to_hub`` uploads exactly the folder ``save_pretrained`` writes (saved into a fresh
temporary directory), so what a Hub user downloads is what ``from_pretrained`` reads; and
``resolve_checkpoint`` is how ``from_pretrained`` takes a Hub repo id as well as a folder
(``huggingface_hub.snapshot_download``: revision, token, cache and offline use as there).
"""

from __future__ import annotations

import json
import math
import re
import tempfile
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import yaml

CARD_FILE = "README.md"
RUN_CONFIG_FILE = "config.yaml"  # the recipe's resolved configuration, beside model/
EVAL_RESULTS_FILE = "eval_results.json"  # the recipe's latest evaluation, beside model/
# Columns the card's table shows first, when the results carry them.
PREFERRED_COLUMNS = ("pdms", "epdms", "ade", "fde", "collision_rate", "offroad_rate")
_REPO_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*/[A-Za-z0-9][A-Za-z0-9_.-]*$")


@dataclass(frozen=True)
class ModelCardInfo:
    """What the card says about training, beyond the model's own config.

    Attributes:
        preset: the training preset's name (e.g. ``tiny``, ``navsim``).
        dataset: the training dataset (a Hub dataset id or a local path).
        eval_results: the evaluation results (``eval_results.json``'s content, or its path).
    """

    preset: str | None = None
    dataset: str | None = None
    eval_results: Mapping | str | Path | None = None

    @classmethod
    def from_run_dir(cls, folder: str | Path) -> ModelCardInfo:
        """Read the preset and dataset from ``folder/config.yaml`` and the table from
        ``folder/eval_results.json``, each only when it exists and looks like the recipe's."""
        folder = Path(folder)
        preset = dataset = None
        config_path = folder / RUN_CONFIG_FILE
        if config_path.is_file():
            try:
                config = yaml.safe_load(config_path.read_text())
            except (yaml.YAMLError, UnicodeDecodeError):
                config = None
            if isinstance(config, Mapping) and isinstance(config.get("preset"), str):
                preset = config["preset"]
                data = config.get("data")
                if isinstance(data, Mapping) and isinstance(data.get("path"), str):
                    dataset = data["path"]
        results = None
        if (folder / EVAL_RESULTS_FILE).is_file():
            try:
                results = read_eval_results(folder / EVAL_RESULTS_FILE)
            except ValueError:
                results = None  # not the recipe's file: the card says none were recorded
        return cls(preset, dataset, results)


def read_eval_results(eval_results: Mapping | str | Path | None) -> Mapping | None:
    """``eval_results`` as a mapping (reading it when it is a path), or ``None``."""
    if eval_results is None or isinstance(eval_results, Mapping):
        return eval_results
    path = Path(eval_results)
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as error:
        raise ValueError(f"{path}: cannot read the evaluation results ({error})") from None
    if not isinstance(data, Mapping) or not isinstance(data.get("planners"), Mapping):
        raise ValueError(f"{path}: not an eval_results.json (no 'planners' mapping)")
    return data


def results_table(results: Mapping) -> str:
    """A Markdown table of ``results["planners"]``: one row per planner, numeric columns.

    The columns are the ``PREFERRED_COLUMNS`` the results carry, then (when there are none)
    every numeric metric of the first planner; missing or non-finite values show as ``-``.
    """
    planners = results.get("planners") or {}
    if not planners:
        return ""
    first = next(iter(planners.values()))
    numeric = [k for k, v in first.items() if isinstance(v, (int, float)) and not isinstance(v, bool)]
    columns = [c for c in PREFERRED_COLUMNS if c in numeric] or numeric
    lines = [
        "| planner | " + " | ".join(columns) + " |",
        "| --- | " + " | ".join("---:" for _ in columns) + " |",
    ]
    for name, entry in planners.items():
        cells = []
        for column in columns:
            value = entry.get(column)
            ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
            cells.append(f"{value:.3f}" if ok else "-")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _is_repo_id(name: str | None) -> bool:
    return bool(name) and bool(_REPO_ID.match(name)) and not Path(name).exists()


def render_card(config, info: ModelCardInfo | None = None, *, merged: bool = False) -> str:
    """The checkpoint's ``README.md``: Hub metadata, then what the model is and how it scored.

    Args:
        config: the planner's ``ReadVLAConfig``.
        info: preset, dataset and evaluation results (``None``: none known).
        merged: a ``save_merged`` export (the backbone is included, no base model needed).
    """
    info = info or ModelCardInfo()
    base = config.base_model_name_or_path
    metadata: dict = {"library_name": "read_vla", "tags": ["read_vla", "driving", "planning", "qwen3_vl"]}
    if _is_repo_id(base):
        metadata["base_model"] = base
    if _is_repo_id(info.dataset):
        metadata["datasets"] = [info.dataset]
    front = yaml.safe_dump(metadata, sort_keys=False).strip()

    standalone = merged or config.llm_training == "full"
    lines = [
        f"---\n{front}\n---",
        "",
        "# READ VLA planner",
        "",
        "A Qwen3-VL fine-tuned into an end-to-end driving planner with a learned, continuous risk field "
        "(READ): one front camera image, a navigation command and the ego state in; "
        f"{config.num_queries} scored trajectory proposals of {config.num_poses} poses and a risk field out.",
        "",
        f"- Base model: `{base}`",
        f"- Training mode: `{config.llm_training}`"
        + (
            " (the backbone is included; the checkpoint stands alone)"
            if standalone
            else " (adapter only: loading needs the base model)"
        ),
        f"- Training preset: `{info.preset}`" if info.preset else "- Training preset: not recorded",
        f"- Dataset: `{info.dataset}`" if info.dataset else "- Dataset: not recorded",
        "",
        "## Evaluation",
        "",
    ]
    results = read_eval_results(info.eval_results)
    table = results_table(results) if results is not None else ""
    if table:
        where = []
        if results.get("split"):
            where.append(f"split `{results['split']}`")
        if results.get("num_scenes") is not None:
            where.append(f"{results['num_scenes']} scenes")
        if results.get("step") is not None:
            where.append(f"after step {results['step']}")
        lines += [f"From `eval_results.json` ({', '.join(where) or 'no split recorded'}):", "", table]
    else:
        lines.append("No evaluation results were recorded with this checkpoint.")
    lines += [
        "",
        "## Use",
        "",
        "```python",
        "from read_vla.planner import Planner",
        "",
        'planner = Planner.from_pretrained("<this folder or repo>")',
        'plan = planner.plan("front_camera.jpg", "turn left", velocity=5.0)',
        "```",
        "",
    ]
    return "\n".join(lines)


def card_for(model, save_directory, info: ModelCardInfo | None, *, merged: bool = False) -> str:
    """The card ``save_pretrained`` writes: ``info``, or the run folder around ``save_directory``."""
    if info is None:
        info = ModelCardInfo.from_run_dir(Path(save_directory).resolve().parent)
    return render_card(model.config, info, merged=merged)


def push_to_hub(
    model,
    repo_id: str,
    *,
    commit_message: str = "Upload READ VLA planner",
    private: bool | None = None,
    token: str | bool | None = None,
    revision: str | None = None,
    create_pr: bool = False,
    model_card: ModelCardInfo | None = None,
    mirror: bool = True,
):
    """Save ``model`` with ``save_pretrained`` into a fresh folder and upload that folder.

    Args:
        repo_id: ``owner/name`` of the model repository (created when missing).
        model_card: what the card says about training (``save_pretrained``'s argument).
        mirror: delete remote files the new checkpoint does not have (a stale ``backbone/`` or
            ``adapter/`` of an earlier upload would change what loads); ``.gitattributes`` stays.
        commit_message, private, token, revision, create_pr: as ``huggingface_hub.HfApi``.

    Returns:
        ``huggingface_hub.CommitInfo`` of the upload.
    """
    if not isinstance(repo_id, str) or not _REPO_ID.match(repo_id):
        raise ValueError(f"repo_id must be 'owner/name', got {repo_id!r}")
    with tempfile.TemporaryDirectory(prefix="read_vla_push_") as work:
        folder = Path(work) / "checkpoint"  # does not exist yet: save_pretrained writes it
        model.save_pretrained(folder, model_card=model_card)
        return upload_folder(
            folder,
            repo_id,
            commit_message=commit_message,
            private=private,
            token=token,
            revision=revision,
            create_pr=create_pr,
            mirror=mirror,
        )


def upload_folder(
    folder,
    repo_id: str,
    *,
    commit_message: str = "Upload READ VLA planner",
    private: bool | None = None,
    token: str | bool | None = None,
    revision: str | None = None,
    create_pr: bool = False,
    mirror: bool = True,
):
    """Upload a saved planner ``folder`` to the model repo ``repo_id`` (created when missing).

    Keywords as ``push_to_hub``. Returns ``huggingface_hub.CommitInfo``.
    """
    from huggingface_hub import HfApi

    if not isinstance(repo_id, str) or not _REPO_ID.match(repo_id):
        raise ValueError(f"repo_id must be 'owner/name', got {repo_id!r}")
    api = HfApi(token=token)
    api.create_repo(repo_id, private=private, repo_type="model", exist_ok=True)
    return api.upload_folder(
        repo_id=repo_id,
        folder_path=Path(folder),
        repo_type="model",
        commit_message=commit_message,
        revision=revision,
        create_pr=create_pr,
        delete_patterns=["*"] if mirror else None,
    )


def resolve_checkpoint(
    name_or_path,
    *,
    revision: str | None = None,
    token: str | bool | None = None,
    cache_dir=None,
    local_files_only: bool = False,
    force_download: bool = False,
) -> Path:
    """The local folder of a planner checkpoint: ``name_or_path`` itself, or a Hub repo's snapshot.

    A path that exists is used as it is. Otherwise an ``owner/name`` is fetched (or found in
    the cache, with ``local_files_only``) by ``huggingface_hub.snapshot_download``.

    Raises:
        FileNotFoundError: neither a folder nor a repo id; or a repo, revision or cached copy
            that cannot be found (the message says which, and how to fix it).
    """
    path = Path(name_or_path)
    if path.exists():
        return path
    name = str(name_or_path)
    if not _REPO_ID.match(name):
        raise FileNotFoundError(f"{name}: no such checkpoint folder, and not a Hub repo id (owner/name)")
    from huggingface_hub import snapshot_download
    from huggingface_hub.errors import (
        GatedRepoError,
        LocalEntryNotFoundError,
        RepositoryNotFoundError,
        RevisionNotFoundError,
    )

    try:
        return Path(
            snapshot_download(
                name,
                repo_type="model",
                revision=revision,
                token=token,
                cache_dir=cache_dir,
                local_files_only=local_files_only,
                force_download=force_download,
            )
        )
    except RevisionNotFoundError:
        raise FileNotFoundError(f"{name}: the Hub repo has no revision {revision!r}") from None
    except GatedRepoError:
        raise FileNotFoundError(
            f"{name}: the Hub repo is gated; accept its terms and pass token=..."
        ) from None
    except RepositoryNotFoundError:
        raise FileNotFoundError(
            f"{name}: no such Hub model repo (or it is private: pass token=...); a local folder of that name "
            "does not exist either"
        ) from None
    except LocalEntryNotFoundError:
        raise FileNotFoundError(
            f"{name}: not in the Hub cache{f' {cache_dir}' if cache_dir else ''} and downloading is off "
            "(local_files_only or HF_HUB_OFFLINE); download it once online, or pass the local folder"
        ) from None
