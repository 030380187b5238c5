"""Hub conventions: the model card save_pretrained writes, and push_to_hub's folder upload (offline)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
import yaml

from read_vla.model import ConfigError, ReadVLAForPlanning
from read_vla.model.hub import ModelCardInfo, render_card, results_table

from .conftest import small_config

RESULTS = {
    "split": "test",
    "step": 40,
    "num_scenes": 12,
    "planners": {
        # ade_straight is not a headline column: the table leaves it out.
        "model": {
            "ade_straight": 0.9,
            "pdms": 0.81234,
            "ade": 1.2345,
            "fde": 2.5,
            "collision_rate": 0.1,
            "offroad_rate": 0.0,
        },
        "constant_velocity": {"pdms": 0.5, "ade": 3.0, "fde": float("nan"), "collision_rate": 0.25},
    },
}
TABLE = (
    "| planner | pdms | ade | fde | collision_rate | offroad_rate |\n"
    "| --- | ---: | ---: | ---: | ---: | ---: |\n"
    "| model | 0.812 | 1.234 | 2.500 | 0.100 | 0.000 |\n"
    "| constant_velocity | 0.500 | 3.000 | - | 0.250 | - |"
)


@pytest.fixture(scope="module")
def model(tiny_base):
    return ReadVLAForPlanning.from_base(tiny_base, small_config())


def front_matter(card: str) -> dict:
    assert card.startswith("---\n")
    return yaml.safe_load(card.split("---\n")[1])


def test_results_table_prefers_the_headline_columns_and_marks_missing_values():
    assert results_table(RESULTS) == TABLE
    other = {"planners": {"a": {"score": 0.5, "name": "x", "flag": True}}}
    assert results_table(other) == "| planner | score |\n| --- | ---: |\n| a | 0.500 |"
    assert results_table({"planners": {}}) == ""


def test_card_names_base_model_preset_dataset_and_the_evaluation(model):
    config = small_config(base_model_name_or_path="Qwen/Qwen3-VL-2B-Instruct")
    card = render_card(config, ModelCardInfo("navsim", "someone/navsim-read", RESULTS))
    meta = front_matter(card)
    assert meta["base_model"] == "Qwen/Qwen3-VL-2B-Instruct" and meta["library_name"] == "read_vla"
    assert meta["datasets"] == ["someone/navsim-read"]
    assert "- Base model: `Qwen/Qwen3-VL-2B-Instruct`" in card
    assert "- Training mode: `lora` (adapter only: loading needs the base model)" in card
    assert "- Training preset: `navsim`" in card and "- Dataset: `someone/navsim-read`" in card
    assert "From `eval_results.json` (split `test`, 12 scenes, after step 40):\n\n" + TABLE in card
    # A local base model and dataset are named in the text but are no Hub metadata.
    local = render_card(
        small_config(base_model_name_or_path="/models/qwen"), ModelCardInfo(dataset="outputs/data/x")
    )
    assert "base_model" not in front_matter(local) and "datasets" not in front_matter(local)
    assert "- Training preset: not recorded" in local
    assert "No evaluation results were recorded with this checkpoint." in local
    merged = render_card(config, None, merged=True)
    assert "(the backbone is included; the checkpoint stands alone)" in merged


def test_save_pretrained_writes_the_card_of_the_run_it_belongs_to(model, tmp_path):
    run = tmp_path / "run"  # the recipe's layout: config.yaml and eval_results.json beside model/
    run.mkdir()
    (run / "config.yaml").write_text("preset: tiny\ndata:\n  path: outputs/data/synthetic_tiny\n")
    (run / "eval_results.json").write_text(json.dumps(RESULTS))
    model.save_pretrained(run / "model")
    card = (run / "model" / "README.md").read_text()
    assert "- Training preset: `tiny`" in card and "- Dataset: `outputs/data/synthetic_tiny`" in card
    assert TABLE in card
    assert f"- Base model: `{model.config.base_model_name_or_path}`" in card
    # An explicit ModelCardInfo wins over the run folder; an eval_results path is read.
    (tmp_path / "results.json").write_text(json.dumps({**RESULTS, "step": 7}))
    info = ModelCardInfo(preset="debug", eval_results=tmp_path / "results.json")
    model.save_pretrained(run / "model", overwrite=True, model_card=info)
    card = (run / "model" / "README.md").read_text()
    assert "- Training preset: `debug`" in card and "after step 7" in card
    # Outside a run folder the card says what it does not know; the checkpoint still loads.
    model.save_pretrained(tmp_path / "alone")
    assert "- Training preset: not recorded" in (tmp_path / "alone" / "README.md").read_text()
    assert (
        ReadVLAForPlanning.from_pretrained(tmp_path / "alone").config.num_queries == model.config.num_queries
    )
    (tmp_path / "broken.json").write_text("{")
    with pytest.raises(ValueError, match=r"broken.json: cannot read the evaluation results"):
        model.save_pretrained(
            tmp_path / "never", model_card=ModelCardInfo(eval_results=tmp_path / "broken.json")
        )
    assert not (tmp_path / "never").exists()


class FakeApi:
    """Stands in for huggingface_hub.HfApi: records calls and the uploaded folder's files."""

    calls: list = []

    def __init__(self, token=None):
        self.token = token

    def create_repo(self, repo_id, **kwargs):
        FakeApi.calls.append(("create_repo", repo_id, kwargs))

    def upload_folder(self, *, repo_id, folder_path, **kwargs):
        folder = Path(folder_path)
        files = sorted(str(p.relative_to(folder)) for p in folder.rglob("*") if p.is_file())
        FakeApi.calls.append(("upload_folder", repo_id, kwargs, files))
        return "commit-info"


def files_of(folder: Path) -> list[str]:
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*") if p.is_file())


def test_push_to_hub_uploads_exactly_the_folder_save_pretrained_writes(model, tmp_path, monkeypatch):
    import huggingface_hub

    FakeApi.calls = []
    monkeypatch.setattr(huggingface_hub, "HfApi", FakeApi)
    info = ModelCardInfo(preset="tiny")
    result = model.push_to_hub("someone/read-vla-tiny", token="t0k", private=True, model_card=info)
    assert result == "commit-info"
    (create, repo, create_kwargs), (upload, repo2, upload_kwargs, uploaded) = FakeApi.calls
    assert create == "create_repo" and repo == repo2 == "someone/read-vla-tiny"
    assert create_kwargs["exist_ok"] and create_kwargs["private"] is True
    assert upload == "upload_folder" and upload_kwargs["repo_type"] == "model"
    assert upload_kwargs["delete_patterns"] == ["*"]  # the repo mirrors this checkpoint
    model.save_pretrained(tmp_path / "local", model_card=info)
    assert uploaded == files_of(tmp_path / "local")
    assert {"README.md", "config.json", "heads.safetensors", "statistics.json"} <= set(uploaded)
    assert any(name.startswith("adapter/") for name in uploaded)

    FakeApi.calls = []
    model.push_to_hub("someone/read-vla-tiny", mirror=False, commit_message="step 40")
    assert FakeApi.calls[1][2]["delete_patterns"] is None
    assert FakeApi.calls[1][2]["commit_message"] == "step 40"
    with pytest.raises(ValueError, match=r"repo_id must be 'owner/name', got 'no-owner'"):
        model.push_to_hub("no-owner")


def test_save_pretrained_pushes_when_asked_and_refuses_what_it_does_not_know(model, tmp_path, monkeypatch):
    import huggingface_hub

    FakeApi.calls = []
    monkeypatch.setattr(huggingface_hub, "HfApi", FakeApi)
    model.save_pretrained(
        tmp_path / "pushed", push_to_hub=True, repo_id="someone/read-vla-tiny", private=True
    )
    (create, repo, create_kwargs), (upload, _, _, uploaded) = FakeApi.calls
    assert repo == "someone/read-vla-tiny" and create_kwargs["private"] is True
    assert uploaded == files_of(tmp_path / "pushed")
    with pytest.raises(ValueError, match=r"push_to_hub=True\) needs repo_id='owner/name'"):
        model.save_pretrained(tmp_path / "nowhere", push_to_hub=True)
    with pytest.raises(
        TypeError, match=r"unexpected arguments \['private'\] \(the Hub keywords need push_to_hub=True\)"
    ):
        model.save_pretrained(tmp_path / "nowhere", private=True)
    with pytest.raises(TypeError, match=r"unexpected arguments \['max_shard_size'\]"):
        model.save_pretrained(tmp_path / "nowhere", max_shard_size="1GB")
    model.save_pretrained(tmp_path / "other_rank", is_main_process=False)
    assert not (tmp_path / "nowhere").exists() and not (tmp_path / "other_rank").exists()


def _hub_cache(folder: Path, repo_id: str, commit: str, cache: Path) -> Path:
    """The layout huggingface_hub keeps a downloaded model repo in (refs/main -> snapshots/<commit>)."""
    import shutil

    root = cache / ("models--" + repo_id.replace("/", "--"))
    (root / "refs").mkdir(parents=True)
    (root / "refs" / "main").write_text(commit)
    shutil.copytree(folder, root / "snapshots" / commit)
    return root / "snapshots" / commit


def test_from_pretrained_takes_a_hub_repo_id_offline_from_the_cache(model, tmp_path):
    from read_vla.planner import Planner

    model.save_pretrained(tmp_path / "ckpt")
    commit = "0123456789abcdef0123456789abcdef01234567"
    _hub_cache(tmp_path / "ckpt", "someone/read-vla-tiny", commit, tmp_path / "cache")
    for revision in (None, commit):
        loaded = ReadVLAForPlanning.from_pretrained(
            "someone/read-vla-tiny", cache_dir=tmp_path / "cache", local_files_only=True, revision=revision
        )
        for name, value in model.trajectory_head.state_dict().items():
            assert torch.equal(loaded.trajectory_head.state_dict()[name], value), name
    planner = Planner.from_pretrained(
        "someone/read-vla-tiny", cache_dir=tmp_path / "cache", local_files_only=True
    )
    assert planner.model.config.to_diff_dict() == loaded.config.to_diff_dict()
    with pytest.raises(FileNotFoundError, match=r"someone/other: not in the Hub cache .* downloading is off"):
        ReadVLAForPlanning.from_pretrained(
            "someone/other", cache_dir=tmp_path / "cache", local_files_only=True
        )
    with pytest.raises(FileNotFoundError, match=r"no such checkpoint folder, and not a Hub repo id"):
        ReadVLAForPlanning.from_pretrained(tmp_path / "missing" / "ckpt")
    with pytest.raises(TypeError, match=r"unexpected arguments \['device_map'\]"):
        ReadVLAForPlanning.from_pretrained(tmp_path / "ckpt", device_map="auto")


def test_the_planner_builds_from_its_config_alone_and_through_the_auto_classes(model, tmp_path):
    from transformers import AutoModel

    shapes = {name: tuple(p.shape) for name, p in model.named_parameters()}
    for built in (ReadVLAForPlanning(model.config), AutoModel.from_config(model.config)):
        assert type(built) is ReadVLAForPlanning
        assert {name: tuple(p.shape) for name, p in built.named_parameters()} == shapes
    model.save_pretrained(tmp_path / "ckpt")
    loaded = AutoModel.from_pretrained(tmp_path / "ckpt")
    assert type(loaded) is ReadVLAForPlanning and not loaded.training
    for name, value in model.field_decoder.state_dict().items():
        assert torch.equal(loaded.field_decoder.state_dict()[name], value), name
    config = ReadVLAForPlanning.config_class(**{**model.config.to_diff_dict(), "backbone_config": None})
    with pytest.raises(ConfigError, match=r"backbone_config is unset.*from_base"):
        ReadVLAForPlanning(config)
