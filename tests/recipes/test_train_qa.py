"""Stage 1 (driving QA): answer-only labels, scoring, the recipe's checks, and its runs through ``accelerate launch``."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[2]
RECIPE = REPO / "recipes" / "train_qa.py"
QA_DEBUG = REPO / "recipes" / "configs" / "qa_debug.yaml"
ACCELERATE = Path(sys.executable).with_name("accelerate")
ONE_THREAD = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    """A tiny random Qwen3-VL, 24 synthetic scenes and their driving questions, shared by every test."""
    from read_vla.data.builders import build_synthetic
    from read_vla.data.qa_builder import build_driving_qa
    from read_vla.testing import make_tiny_base

    root = tmp_path_factory.mktemp("qa_inputs")
    build_synthetic(root / "scenes", 24, seed=0, progress=False)
    build_driving_qa(root / "scenes", root / "qa", progress=False)
    make_tiny_base(root / "base")
    return root


@pytest.fixture(scope="module")
def processor(inputs):
    from transformers import AutoProcessor

    return AutoProcessor.from_pretrained(inputs / "base")


def samples(inputs, count: int = 3) -> list[dict]:
    from read_vla.data.qa_builder import QAPairs, load_driving_qa

    pairs = QAPairs(load_driving_qa(inputs / "qa", "train"))
    return [pairs[i] for i in range(count)]


# ---------------------------------------------------------------------------- labels
@pytest.mark.parametrize("padding_side", ["right", "left"])
def test_only_the_answer_and_its_end_of_turn_are_supervised(inputs, processor, padding_side):
    from read_vla.data.qa_collator import IGNORE_INDEX, DrivingQACollator

    rows = samples(inputs)
    rows[1] = dict(rows[1], answer="left, straight and right")  # a longer answer than the others
    batch = DrivingQACollator(processor, padding_side=padding_side)(rows)
    tokenizer = processor.tokenizer
    end_of_turn = tokenizer.convert_tokens_to_ids("<|im_end|>")
    for index, row in enumerate(rows):
        supervised = batch["labels"][index] != IGNORE_INDEX
        answer = tokenizer(row["answer"], add_special_tokens=False)["input_ids"]
        assert batch["labels"][index][supervised].tolist() == [*answer, end_of_turn]
        positions = supervised.nonzero().flatten()
        assert positions.tolist() == list(range(int(positions[0]), int(positions[-1]) + 1))  # one span
        real = batch["attention_mask"][index].nonzero().flatten()
        assert int(positions[-1]) == int(real[-1])  # the reply ends the row: nothing after it is supervised
        before = batch["input_ids"][index, : int(positions[0])]
        assert tokenizer.decode(before).endswith("<|im_start|>assistant\n")
        assert row["question"] in tokenizer.decode(before)


def test_the_loss_is_the_cross_entropy_of_the_answer_tokens_alone(inputs, processor):
    from transformers import Qwen3VLForConditionalGeneration

    from read_vla.data.qa_collator import DrivingQACollator

    model = Qwen3VLForConditionalGeneration.from_pretrained(inputs / "base").eval()
    batch = DrivingQACollator(processor)(samples(inputs))
    with torch.no_grad():
        output = model(**batch)
    logits, labels = output.logits[:, :-1].float(), batch["labels"][:, 1:]  # position t predicts token t + 1
    mask = labels != -100
    expected = torch.nn.functional.cross_entropy(logits[mask], labels[mask])
    assert torch.allclose(output.loss, expected, atol=1e-5)
    everything = torch.nn.functional.cross_entropy(
        logits[batch["attention_mask"][:, 1:].bool()],
        batch["input_ids"][:, 1:][batch["attention_mask"][:, 1:].bool()],
    )
    assert not torch.allclose(output.loss, everything, atol=1e-3)  # the prompt is not part of it


def test_the_generation_batch_ends_at_the_generation_prompt(inputs, processor):
    from read_vla.data.qa_collator import DrivingQACollator

    rows = samples(inputs)
    batch = DrivingQACollator(processor, with_answers=False)(rows)
    assert "labels" not in batch
    for index, row in enumerate(rows):
        text = processor.tokenizer.decode(batch["input_ids"][index])
        assert text.endswith("<|im_start|>assistant\n") and row["answer"] + "<|im_end|>" not in text
        assert batch["attention_mask"][index, -1] == 1  # left-padded: every row ends at its last token


def test_bad_samples_are_named(inputs, processor):
    from read_vla.data.qa_collator import DrivingQACollator

    row = samples(inputs, 1)[0]
    with pytest.raises(ValueError, match=r"sample 0 \(token '.+'\): 'answer' must be a non-empty string"):
        DrivingQACollator(processor)([dict(row, answer="")])
    with pytest.raises(ValueError, match="sample 0.*missing 'image'"):
        DrivingQACollator(processor)([dict(row, image=None)])


def conversations(inputs):
    from read_vla.data.qa_builder import QAConversations, load_driving_qa

    return QAConversations(load_driving_qa(inputs / "qa", "train"), seed=0)


def test_a_conversation_supervises_every_reply_after_its_own_assistant_header(inputs, processor):
    from read_vla.data.qa_collator import IGNORE_INDEX, DrivingQACollator

    talks = conversations(inputs)
    rows = [talks[i] for i in range(3)]
    assert any(len(row["questions"]) > 1 for row in rows)
    batch = DrivingQACollator(processor)(rows)
    tokenizer = processor.tokenizer
    end_of_turn = tokenizer.convert_tokens_to_ids("<|im_end|>")
    for index, row in enumerate(rows):
        expected = [
            t
            for answer in row["answers"]
            for t in [*tokenizer(answer, add_special_tokens=False)["input_ids"], end_of_turn]
        ]
        supervised = batch["labels"][index] != IGNORE_INDEX
        assert batch["labels"][index][supervised].tolist() == expected
        text = tokenizer.decode(batch["input_ids"][index])
        assert text.count("<|image_pad|>") == int(batch["image_grid_thw"][index].prod()) // 4  # one image
        positions = [text.index(q) for q in row["questions"]]
        assert positions == sorted(positions)  # the questions in the conversation's order


def test_a_one_turn_conversation_is_the_single_question_batch(inputs, processor):
    from read_vla.data.qa_collator import DrivingQACollator

    single = samples(inputs, 2)
    talk = [
        dict(token=r["token"], image=r["image"], questions=[r["question"]], answers=[r["answer"]])
        for r in single
    ]
    collate = DrivingQACollator(processor)
    one, other = collate(single), collate(talk)
    assert one.keys() == other.keys()
    for key in one:
        assert torch.equal(one[key], other[key]), key


def test_conversations_keep_every_question_once_and_follow_ups_after_what_they_follow(inputs):
    import numpy as np

    from read_vla.data.driving_qa import FOLLOW_UPS, conversation_order
    from read_vla.data.qa_builder import QAPairs, load_driving_qa

    talks = conversations(inputs)
    pairs = QAPairs(load_driving_qa(inputs / "qa", "train"))
    assert talks.num_questions == len(pairs) and sorted(talks.answers) == sorted(pairs.answers)
    kinds = [
        "road_bend",
        "bend_distance",
        "junction_distance",
        "junction_exits",
        "lead_vehicle",
        "lead_gap",
        "pedestrian",
    ]
    orders = {tuple(conversation_order(kinds, np.random.default_rng(seed))) for seed in range(40)}
    assert len(orders) > 1  # random
    for order in orders:
        assert sorted(order) == list(range(len(kinds)))
        asked = [kinds[i] for i in order]
        for follow_up, parent in FOLLOW_UPS.items():
            assert asked.index(follow_up) == asked.index(parent) + 1
    assert conversation_order(["lead_gap", "pedestrian"], np.random.default_rng(0)) in ([0, 1], [1, 0])


def test_bad_conversations_are_named(inputs, processor):
    from read_vla.data.qa_collator import DrivingQACollator

    row = conversations(inputs)[0]
    with pytest.raises(
        ValueError, match=r"sample 0 \(token '.+'\): 'answers' must be a list with one answer per question"
    ):
        DrivingQACollator(processor)([dict(row, answers=[*row["answers"], "yes"])])
    with pytest.raises(ValueError, match="sample 0.*every answer must be a non-empty string"):
        DrivingQACollator(processor)([dict(row, answers=[""] * len(row["questions"]))])
    with pytest.raises(ValueError, match="sample 0.*needs with_answers=True"):
        DrivingQACollator(processor, with_answers=False)([row])


# ---------------------------------------------------------------------------- scoring
def test_accuracy_per_kind_balanced_and_against_the_majority_answer():
    from read_vla.eval.driving_qa import majority_answers, qa_accuracy

    kinds = ["lead_vehicle"] * 4 + ["road_bend"] * 3
    answers = ["yes", "no", "no", "no", "left", "right", "straight"]
    replies = ["no", "no", " No.", "yes", "left", "left", "straight"]
    majority = majority_answers(["lead_vehicle", "lead_vehicle", "lead_vehicle"], ["no", "no", "yes"])
    results = qa_accuracy(kinds, answers, replies, majority)
    lead, bend = results["kinds"]["lead_vehicle"], results["kinds"]["road_bend"]
    assert lead["accuracy"] == 0.5 and lead["answers"]["yes"]["accuracy"] == 0.0
    assert lead["balanced_accuracy"] == pytest.approx((0.0 + 2 / 3) / 2)
    assert lead["majority_answer"] == "no" and lead["majority_accuracy"] == 0.75
    assert bend["accuracy"] == pytest.approx(2 / 3) and "majority_answer" not in bend
    assert results["accuracy"] == pytest.approx(4 / 7)


# ---------------------------------------------------------------------------- configuration
@pytest.fixture(scope="module")
def recipe():
    spec = importlib.util.spec_from_file_location("train_qa_recipe", RECIPE)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # as an import would: dataclasses look their module up
    spec.loader.exec_module(module)
    return module


@pytest.fixture
def no_model(monkeypatch, recipe):
    def refuse(*args, **kwargs):
        raise AssertionError("a model was loaded before the configuration error was reported")

    monkeypatch.setattr(recipe, "load_model", refuse)


def common_args(inputs: Path, output_dir: Path, *extra: str) -> list[str]:
    return [
        "--config",
        str(QA_DEBUG),
        "--output-dir",
        str(output_dir),
        "--set",
        f"data.path={inputs / 'qa'}",
        "--set",
        "data.build=false",
        "--set",
        f"model.base={inputs / 'base'}",
        "--set",
        "model.build_tiny_base=false",
        *extra,
    ]


def test_every_qa_preset_is_valid():
    from read_vla.training.config import load_config
    from read_vla.training.qa_config import QATrainingConfig

    for name in ("qa_debug", "qa_tiny", "qa_small", "qa_qwen3vl_2b_navsim"):
        config = load_config(REPO / "recipes" / "configs" / f"{name}.yaml", schema=QATrainingConfig)
        assert config.preset == name and isinstance(config, QATrainingConfig)
    tiny, small = (
        load_config(REPO / "recipes" / "configs" / f"qa_{name}.yaml", schema=QATrainingConfig).to_dict()
        for name in ("tiny", "small")
    )
    assert small["train"].pop("max_steps") == 7000 and tiny["train"].pop("max_steps") == 3000
    assert {**small, "preset": "qa_tiny"} == tiny  # qa_small is qa_tiny trained longer, nothing else
    assert (
        load_config(
            REPO / "recipes" / "configs" / "qa_qwen3vl_2b_navsim.yaml", schema=QATrainingConfig
        ).model.training
        == "lora"
    )


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--set", "model.training=partial"], "config key 'model.training' must be one of lora, full"),
        (["--set", "data.kinds=[weather]"], "config key 'data.kinds' has unknown kind 'weather'"),
        (["--set", "model.config.lora_rank=4"], "unknown config key 'model.config'"),
        (["--set", "data.path=/nowhere/qa"], "driving-QA dataset /nowhere/qa does not exist"),
        (["--set", "model.base=./no/base"], "config key 'model.base'"),
        (["--resume", "/nonexistent/step-00000001"], "no such checkpoint folder"),
    ],
)
def test_bad_configuration_fails_before_any_model_loads(
    recipe, no_model, inputs, tmp_path, capsys, extra, message
):
    assert recipe.main(common_args(inputs, tmp_path / "run", *extra)) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


def test_a_scene_dataset_is_not_taken_for_a_qa_dataset(recipe, no_model, inputs, tmp_path, capsys):
    assert recipe.main(common_args(inputs, tmp_path / "run", "--set", f"data.path={inputs / 'scenes'}")) == 2
    assert "is not a driving-QA dataset (no qa_build.json)" in capsys.readouterr().err


def test_existing_run_needs_resume(recipe, no_model, inputs, tmp_path, capsys):
    out = tmp_path / "run"
    (out / "checkpoints" / "step-00000001").mkdir(parents=True)
    assert recipe.main(common_args(inputs, out)) == 2
    assert "already holds checkpoints of a run; pass --resume auto" in capsys.readouterr().err


# ---------------------------------------------------------------------------- runs
def launch(script: Path, args: list[str], cwd: Path, processes: int = 1) -> subprocess.CompletedProcess:
    """``accelerate launch`` a recipe on CPU with ``processes`` gloo processes, one thread each."""
    env = dict(os.environ, **ONE_THREAD)
    flags = ["--num_processes", str(processes), "--num_machines", "1", "--mixed_precision", "no"]
    flags += ["--dynamo_backend", "no"]
    if processes == 1:
        flags = ["--cpu", *flags]
    else:  # torchrun-started processes on CPU (accelerate's --cpu alone starts several only under MPI)
        env["ACCELERATE_USE_CPU"] = "true"
        flags = ["--multi_gpu", *flags, "--main_process_port", str(free_port())]
    result = subprocess.run(
        [str(ACCELERATE), "launch", *flags, str(script), *args],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, (
        f"exit {result.returncode}\n{result.stdout[-4000:]}\n{result.stderr[-4000:]}"
    )
    return result


def free_port() -> int:
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@pytest.fixture(scope="module")
def straight(inputs, tmp_path_factory):
    """Four LoRA steps without interruption."""
    out = tmp_path_factory.mktemp("qa_straight") / "run"
    launch(RECIPE, common_args(inputs, out, "--set", "train.max_steps=4"), cwd=out.parent)
    return out


@pytest.mark.slow
def test_the_debug_preset_trains_evaluates_and_exports_a_qwen3_vl_folder(inputs, straight):
    from safetensors.torch import load_file
    from transformers import AutoProcessor, Qwen3VLForConditionalGeneration

    from read_vla.data.qa_collator import DrivingQACollator
    from read_vla.training.checkpoint import list_checkpoints

    assert "model:" in (straight / "config.yaml").read_text()
    checkpoints = list_checkpoints(straight / "checkpoints")
    assert [c.name for c in checkpoints] == ["step-00000003", "step-00000004"]  # keep_last 2
    assert "lora_rank: 4" in (checkpoints[-1] / "config.yaml").read_text()
    results = json.loads((straight / "eval_results.json").read_text())
    assert results["split"] == "test" and results["step"] == 4 and results["num_questions"] == 8
    assert set(results["kinds"]) and all(0 <= k["accuracy"] <= 1 for k in results["kinds"].values())
    assert len(results["examples"]) == 2 and {"question", "answer", "reply"} <= set(results["examples"][0])

    # The export is an ordinary Qwen3-VL folder whose weights are the base with the trained LoRA merged in.
    exported = Qwen3VLForConditionalGeneration.from_pretrained(straight / "model").eval()
    AutoProcessor.from_pretrained(straight / "model")
    from peft import LoraConfig, get_peft_model

    base = Qwen3VLForConditionalGeneration.from_pretrained(inputs / "base")
    lora = LoraConfig(
        r=4,
        lora_alpha=8,
        target_modules=r"(.*\.)?language_model\.layers\.\d+\.(.*\.)?(q_proj|k_proj|v_proj|o_proj|gate_proj|up_proj|down_proj)",
    )
    peft_model = get_peft_model(base, lora)
    trained = load_file(str(checkpoints[-1] / "model.safetensors"))
    assert trained and all("lora_" in name for name in trained)
    missing = peft_model.load_state_dict(trained, strict=False)
    assert not missing.unexpected_keys
    merged = peft_model.merge_and_unload().eval()
    batch = DrivingQACollator(AutoProcessor.from_pretrained(inputs / "base"))(samples(inputs))
    with torch.no_grad():
        want, got = merged(**batch).logits, exported(**batch).logits
        untrained = Qwen3VLForConditionalGeneration.from_pretrained(inputs / "base").eval()(**batch).logits
    assert torch.allclose(want, got, atol=1e-5)
    assert not torch.allclose(untrained, got, atol=1e-5)  # training changed the model


@pytest.mark.slow
def test_a_stopped_run_resumes_to_the_same_weights(inputs, straight, tmp_path):
    from safetensors.torch import load_file

    out = tmp_path / "run"
    launch(
        RECIPE,
        common_args(inputs, out, "--set", "train.max_steps=4", "--set", "train.exit_after_steps=2"),
        cwd=tmp_path,
    )
    assert not (out / "model").exists() and not (out / "eval_results.json").exists()
    result = launch(
        RECIPE, [*common_args(inputs, out, "--set", "train.max_steps=4"), "--resume", "auto"], cwd=tmp_path
    )
    assert "resumed from" in result.stdout and "step-00000002" in result.stdout
    a = load_file(str(straight / "checkpoints" / "step-00000004" / "model.safetensors"))
    b = load_file(str(out / "checkpoints" / "step-00000004" / "model.safetensors"))
    assert a.keys() == b.keys()
    assert max((a[k] - b[k]).abs().max().item() for k in a) < 1e-6


@pytest.mark.slow
def test_two_processes_train_evaluate_during_the_run_and_score_every_question(inputs, straight, tmp_path):
    out = tmp_path / "run"
    extra = ["--set", "train.max_steps=2", "--set", "eval.every_steps=1", "--set", "eval.num_questions=5"]
    result = launch(RECIPE, common_args(inputs, out, *extra), cwd=tmp_path, processes=2)
    assert "validation at step 1:" in result.stdout
    two, one = (json.loads((run / "eval_results.json").read_text()) for run in (out, straight))
    assert two["num_questions"] == one["num_questions"] == 8  # the shards' padding is dropped again
    assert [e["question"] for e in two["examples"]] == [e["question"] for e in one["examples"]]


@pytest.mark.slow
def test_stage_2_starts_from_the_stage_1_folder(inputs, straight, tmp_path):
    from read_vla.model import ReadVLAForPlanning

    out = tmp_path / "stage2"
    args = [
        "--config",
        str(REPO / "recipes" / "configs" / "debug.yaml"),
        "--output-dir",
        str(out),
        "--set",
        f"data.path={inputs / 'scenes'}",
        "--set",
        "data.build_synthetic=false",
        "--set",
        f"model.base={straight / 'model'}",
        "--set",
        "model.build_tiny_base=false",
        "--set",
        "train.max_steps=2",
    ]
    launch(REPO / "recipes" / "train_vla.py", args, cwd=tmp_path)
    planner = ReadVLAForPlanning.from_pretrained(out / "model")
    assert Path(planner.config.base_model_name_or_path).resolve() == (straight / "model").resolve()
