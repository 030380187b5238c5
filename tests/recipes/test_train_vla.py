"""The training recipe end to end, through the real ``accelerate launch`` entry, on CPU.

Every run uses the debug preset on a 24-scene synthetic dataset and a tiny random
backbone built once per session.
"""

import importlib.util
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from read_vla.training.checkpoint import list_checkpoints, load_checkpoint, verify_checkpoint

REPO = Path(__file__).resolve().parents[2]
RECIPE = REPO / "recipes" / "train_vla.py"
DEBUG = REPO / "recipes" / "configs" / "debug.yaml"
ACCELERATE = Path(sys.executable).with_name("accelerate")
# Launched runs use one thread per process: the tests' numbers do not depend on it and a
# shared machine stays usable (pytest -m "not slow" leaves these runs out altogether).
ONE_THREAD = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


@pytest.fixture(scope="session")
def inputs(tmp_path_factory):
    """A 24-scene synthetic dataset and a tiny random Qwen3-VL, shared by every run."""
    from read_vla.data.builders import build_synthetic
    from read_vla.testing import make_tiny_base

    root = tmp_path_factory.mktemp("train_inputs")
    build_synthetic(root / "data", 24, seed=0, progress=False)
    make_tiny_base(root / "base")
    return root


def common_args(inputs: Path, output_dir: Path, *extra: str) -> list[str]:
    return [
        "--config",
        str(DEBUG),
        "--output-dir",
        str(output_dir),
        "--set",
        f"data.path={inputs / 'data'}",
        "--set",
        "data.build_synthetic=false",
        "--set",
        f"model.base={inputs / 'base'}",
        "--set",
        "model.build_tiny_base=false",
        *extra,
    ]


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def launch(
    args: list[str], cwd: Path, processes: int = 1, recipe: Path = RECIPE
) -> subprocess.CompletedProcess:
    """``accelerate launch`` a recipe (default this one) on CPU with ``processes`` gloo processes, one thread each."""
    env = dict(os.environ, **ONE_THREAD)
    flags = ["--num_processes", str(processes), "--num_machines", "1", "--mixed_precision", "no"]
    flags += ["--dynamo_backend", "no"]
    if processes == 1:
        flags = ["--cpu", *flags]
    else:
        # torchrun-started processes on CPU (accelerate's --cpu alone starts several only under MPI).
        env["ACCELERATE_USE_CPU"] = "true"
        flags = ["--multi_gpu", *flags, "--main_process_port", str(free_port())]
    result = subprocess.run(
        [str(ACCELERATE), "launch", *flags, str(recipe), *args],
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


def trained_tensors(checkpoint: Path) -> dict[str, torch.Tensor]:
    return load_file(str(checkpoint / "model.safetensors"))


def max_difference(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> float:
    assert a.keys() == b.keys()
    return max((a[k].double() - b[k].double()).abs().max().item() for k in a)


# ---------------------------------------------------------------------------- runs shared by tests
@pytest.fixture(scope="module")
def straight(inputs, tmp_path_factory):
    """Four optimizer steps without interruption."""
    out = tmp_path_factory.mktemp("straight") / "run"
    result = launch(common_args(inputs, out, "--set", "train.max_steps=4"), cwd=out.parent)
    return out, result


@pytest.fixture(scope="module")
def interrupted(inputs, tmp_path_factory):
    """The same four-step run, stopped after two steps (same schedule: exit_after_steps)."""
    out = tmp_path_factory.mktemp("interrupted") / "run"
    result = launch(
        common_args(inputs, out, "--set", "train.max_steps=4", "--set", "train.exit_after_steps=2"),
        cwd=out.parent,
    )
    return out, result


# ---------------------------------------------------------------------------- tests
@pytest.mark.slow
def test_debug_preset_trains_and_writes_a_loadable_checkpoint(straight):
    from read_vla.model import ReadVLAForPlanning

    out, result = straight
    assert "effective global batch 2 = 2 per device x 1 processes x 1 accumulation" in result.stdout
    assert "preset: debug" in result.stdout  # the resolved configuration is printed
    checkpoints = list_checkpoints(out / "checkpoints")
    assert [c.name for c in checkpoints] == ["step-00000003", "step-00000004"]  # keep_last: 2
    for checkpoint in checkpoints:
        assert verify_checkpoint(checkpoint) is None
        assert (checkpoint / "config.yaml").read_text() == (out / "config.yaml").read_text()
    assert load_checkpoint(checkpoints[-1]).trainer_state["samples_seen"] == 8

    planner = ReadVLAForPlanning.from_pretrained(out / "model")
    saved = trained_tensors(checkpoints[-1])
    for name, parameter in planner.named_parameters():
        if name.startswith(("field_decoder.", "trajectory_head.")):
            assert torch.equal(parameter.detach(), saved[name]), name

    results = json.loads((out / "eval_results.json").read_text())
    assert results["split"] == "test" and results["step"] == 4
    assert {"model", "constant_velocity", "constant_acceleration", "expert"} <= set(results["planners"])
    for entry in results["planners"].values():
        assert entry["num_scenes"] == results["num_scenes"] > 0
        assert {"ade", "fde", "collision_rate", "offroad_rate"} <= set(entry)
        # NAVSIM's PDM score and its sub-scores for the model and every baseline (eval.pdm).
        assert {"pdms", "no_at_fault_collisions", "drivable_area_compliance", "ego_progress"} <= set(entry)
        assert 0.0 <= entry["pdms"] <= 1.0
        assert {"ade_straight", "fde_straight"} <= set(entry)  # errors split by turning and command
    # Whether the model reads its inputs: image and command sensitivity, the field's quality.
    sensitivity = results["sensitivity"]["model"]
    assert {"ade_own_image", "ade_shuffled_image", "final_gap", "risk_state_spread"} <= set(sensitivity)
    assert sensitivity["ade_own_image"] == pytest.approx(results["planners"]["model"]["ade"])
    assert {"auroc_non_drivable", "auroc_agent", "relative_spread"} <= set(results["field"]["model"])
    assert "scene_blind_reference" in results["field"]
    # The export's model card carries the final table (the export is written before it).
    card = (out / "model" / "README.md").read_text()
    model_pdms = results["planners"]["model"]["pdms"]
    assert "| model | " in card and f"{model_pdms:.3f}" in card
    assert list((out / "logs").rglob("events.out.tfevents.*")), "TensorBoard scalars are written"


@pytest.mark.slow
def test_resume_equals_an_uninterrupted_run(inputs, straight, interrupted, tmp_path):
    out, first = interrupted
    assert "stopped at step 2/4" in first.stdout
    assert not (out / "model").exists(), "an interrupted run exports nothing"
    run = tmp_path / "run"
    shutil.copytree(out, run)
    result = launch(common_args(inputs, run, "--set", "train.max_steps=4", "--resume", "auto"), cwd=tmp_path)
    assert f"resumed from {run / 'checkpoints' / 'step-00000002'} at step 2" in result.stdout
    reference = list_checkpoints(straight[0] / "checkpoints")[-1]
    resumed = list_checkpoints(run / "checkpoints")[-1]
    assert resumed.name == reference.name == "step-00000004"
    assert max_difference(trained_tensors(reference), trained_tensors(resumed)) <= 1e-6
    a, b = load_checkpoint(reference), load_checkpoint(resumed)
    assert a.trainer_state == b.trainer_state
    assert a.scheduler_state == b.scheduler_state
    assert json.loads((straight[0] / "eval_results.json").read_text()) == json.loads(
        (run / "eval_results.json").read_text()
    )


@pytest.mark.slow
def test_damaged_newest_checkpoint_is_skipped(inputs, straight, interrupted, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(interrupted[0], run)
    newest = run / "checkpoints" / "step-00000002"
    weights = newest / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:-16])  # a write cut short
    result = launch(common_args(inputs, run, "--set", "train.max_steps=4", "--resume", "auto"), cwd=tmp_path)
    assert f"skipping checkpoint {newest}: model.safetensors has" in result.stdout
    assert f"resumed from {run / 'checkpoints' / 'step-00000001'} at step 1" in result.stdout
    reference = list_checkpoints(straight[0] / "checkpoints")[-1]
    resumed = list_checkpoints(run / "checkpoints")[-1]
    assert max_difference(trained_tensors(reference), trained_tensors(resumed)) <= 1e-6


@pytest.mark.slow
def test_two_processes_and_accumulation_match_one_process(inputs, tmp_path):
    """Global batch 2 three ways: 1 process x 2, 2 gloo processes x 1, 1 process x 1 x 2 accumulation.

    Tolerance 1e-5 on every trained tensor after 3 steps, under these settings:
    - dropout off: each process draws its own masks;
    - AdamW eps 1e-6: gradients that are zero up to rounding (conv biases before a GroupNorm)
      would otherwise become full-size steps of random sign; real gradients are far larger;
    All five field constraints stay on: ``ndr`` and ``agent`` are per-scene means, so a
    batch split across processes or micro-batches weighs every scene alike (every scene of
    this data has non-drivable and agent cells; a scene without any would count in its
    micro-batch's mean but not in the whole batch's).
    """
    settings = [
        "--set",
        "train.max_steps=3",
        "--set",
        "model.config.lora_dropout=0",
        "--set",
        "optim.eps=1e-6",
    ]
    settings += [
        "--set",
        "eval.final=false",
        "--set",
        "checkpoint.export_final=false",
        "--set",
        "logging.trackers=[]",
    ]
    runs = {name: tmp_path / name for name in ("one", "two", "accumulated")}
    launch(
        common_args(inputs, runs["one"], *settings, "--set", "train.per_device_batch_size=2"), cwd=tmp_path
    )
    result = launch(
        common_args(inputs, runs["two"], *settings, "--set", "train.per_device_batch_size=1"),
        cwd=tmp_path,
        processes=2,
    )
    assert "effective global batch 2 = 1 per device x 2 processes x 1 accumulation" in result.stdout
    accumulated = ["--set", "train.per_device_batch_size=1", "--set", "train.gradient_accumulation_steps=2"]
    launch(common_args(inputs, runs["accumulated"], *settings, *accumulated), cwd=tmp_path)
    final = {name: list_checkpoints(out / "checkpoints")[-1] for name, out in runs.items()}
    assert sorted(p.name for p in (final["two"] / "rng").iterdir()) == [
        "rank-00000.safetensors",
        "rank-00001.safetensors",
    ]
    reference = trained_tensors(final["one"])
    assert max_difference(reference, trained_tensors(final["two"])) <= 1e-5
    assert max_difference(reference, trained_tensors(final["accumulated"])) <= 1e-5


@pytest.mark.slow
def test_the_no_field_control_trains_on_two_processes(inputs, tmp_path):
    """beta_field = 0 under DDP: the frozen decoder is no unused parameter, and no field is saved
    among the trained weights or judged in the final evaluation."""
    out = tmp_path / "run"
    settings = ["--set", "train.max_steps=2", "--set", "train.per_device_batch_size=1"]
    settings += ["--set", "model.config.beta_field=0", "--set", "logging.trackers=[]"]
    launch(common_args(inputs, out, *settings), cwd=tmp_path, processes=2)
    trained = trained_tensors(list_checkpoints(out / "checkpoints")[-1])
    assert trained and not any(name.startswith("field_decoder.") for name in trained)
    assert any(name.startswith("trajectory_head.") for name in trained)
    results = json.loads((out / "eval_results.json").read_text())
    assert "field" not in results and results["planners"]["model"]["num_scenes"] > 0


@pytest.mark.slow
def test_sigterm_saves_a_checkpoint_and_exits_cleanly(inputs, tmp_path):
    out = tmp_path / "run"
    args = common_args(inputs, out, "--set", "train.max_steps=200", "--set", "checkpoint.every_steps=0")
    env = dict(os.environ, PYTHONUNBUFFERED="1", **ONE_THREAD)  # see each log line as it is printed
    with open(tmp_path / "stderr.txt", "w") as stderr:
        process = subprocess.Popen(
            [sys.executable, str(RECIPE), *args],
            cwd=tmp_path,
            stdout=subprocess.PIPE,
            stderr=stderr,
            text=True,
            env=env,
        )
        lines = []
        try:
            for line in process.stdout:
                lines.append(line)
                if line.startswith("step 1/200 "):
                    process.send_signal(signal.SIGTERM)
                    break
            lines.extend(process.stdout)
            assert process.wait(timeout=120) == 0, (
                "".join(lines[-40:]) + (tmp_path / "stderr.txt").read_text()[-3000:]
            )
        finally:
            if process.poll() is None:
                process.kill()
    output = "".join(lines)
    assert "received SIGTERM" in output
    (checkpoint,) = list_checkpoints(out / "checkpoints")
    assert verify_checkpoint(checkpoint) is None
    assert 1 <= load_checkpoint(checkpoint).step < 200
    assert f"continue with --resume auto --output-dir {out}" in output
    assert not (out / "model").exists()


# ---------------------------------------------------------------------------- configuration errors
@pytest.fixture(scope="module")
def recipe():
    spec = importlib.util.spec_from_file_location("train_vla_recipe", RECIPE)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # as an import would: dataclasses look their module up
    spec.loader.exec_module(module)
    return module


@pytest.fixture
def no_model(monkeypatch):
    """Fail the test if a model is loaded: configuration errors must come first."""
    from read_vla.model import ReadVLAForPlanning

    def refuse(*args, **kwargs):
        raise AssertionError("a model was loaded before the configuration error was reported")

    monkeypatch.setattr(ReadVLAForPlanning, "from_base", classmethod(refuse))


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--set", "optim.lrr=1"], "unknown config key 'optim.lrr'"),
        (
            ["--set", "model.config.num_risk_token=4"],
            "config key 'model.config.num_risk_token' is not a ReadVLAConfig field; did you mean "
            "'model.config.num_risk_tokens'?",
        ),
        (["--set", "model.config.lora_rank=0"], "ReadVLAConfig.lora_rank must be a positive integer"),
        (
            ["--set", "model.config.risk_token_ids=[1]"],
            "'model.config.risk_token_ids' is set from the backbone",
        ),
        (["--set", "train.per_device_batch_size=zero"], "'train.per_device_batch_size' expects an integer"),
        (
            ["--resume", "/nonexistent/step-00000001"],
            "--resume /nonexistent/step-00000001: no such checkpoint",
        ),
    ],
)
def test_bad_configuration_fails_before_any_model_loads(
    recipe, no_model, inputs, tmp_path, capsys, extra, message
):
    assert recipe.main(common_args(inputs, tmp_path / "run", *extra)) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


def test_missing_dataset_and_statistics(recipe, no_model, inputs, tmp_path, capsys):
    args = common_args(inputs, tmp_path / "run")
    missing = tmp_path / "nowhere"
    assert recipe.main([*args, "--set", f"data.path={missing}"]) == 2
    assert f"config key 'data.path': dataset {missing} does not exist" in capsys.readouterr().err
    no_statistics = tmp_path / "copy"
    shutil.copytree(inputs / "data", no_statistics)
    (no_statistics / "statistics.json").unlink()
    assert recipe.main([*args, "--set", f"data.path={no_statistics}"]) == 2
    assert f"{no_statistics} has no statistics.json beside the data" in capsys.readouterr().err
    assert recipe.main([*args, "--config", str(tmp_path / "absent.yaml")]) == 2
    assert "absent.yaml does not exist" in capsys.readouterr().err
    a_file = tmp_path / "scenes.parquet"
    a_file.write_bytes(b"")
    assert recipe.main([*args, "--set", f"data.path={a_file}"]) == 2
    assert (
        capsys.readouterr()
        .err.strip()
        .endswith(
            f"data.path {a_file} is a file; give the dataset folder a data_prep builder wrote "
            "(or, with data.build_synthetic, a new folder to build into)"
        )
    )


def test_an_output_folder_that_cannot_be_written_fails_first(
    recipe, no_model, inputs, tmp_path, capsys, monkeypatch
):
    locked = tmp_path / "locked"
    locked.mkdir()
    real_access = os.access
    monkeypatch.setattr(os, "access", lambda path, mode: real_access(path, mode) and Path(path) != locked)
    assert recipe.main(common_args(inputs, locked / "run")) == 2  # root may write anywhere: as a user
    assert (
        capsys.readouterr()
        .err.strip()
        .endswith(
            f"output_dir (--output-dir) {locked / 'run'}: permission denied (cannot create it in {locked}); "
            "choose a folder you can write"
        )
    )
    a_file = tmp_path / "file"
    a_file.write_text("")
    assert recipe.main(common_args(inputs, a_file / "run")) == 2
    assert f"{a_file} is a file, so the folder cannot be created" in capsys.readouterr().err


def test_existing_run_needs_resume(recipe, no_model, inputs, tmp_path, capsys):
    out = tmp_path / "run"
    (out / "checkpoints" / "step-00000001").mkdir(parents=True)
    assert recipe.main(common_args(inputs, out)) == 2
    assert "already holds checkpoints of a run; pass --resume auto" in capsys.readouterr().err


def test_accelerate_configs_are_valid():
    from accelerate.commands.config.config_args import load_config_from_file
    from transformers.models.qwen3_vl import modeling_qwen3_vl

    configs = sorted((REPO / "recipes" / "accelerate").glob("*.yaml"))
    names = {c.stem for c in configs}
    assert {
        "cpu",
        "single_gpu",
        "multi_gpu",
        "fsdp",
        "deepspeed_zero2",
        "deepspeed_zero3",
        "multi_node",
    } <= names
    for path in configs:
        load_config_from_file(str(path))
    fsdp = load_config_from_file(str(REPO / "recipes" / "accelerate" / "fsdp.yaml")).fsdp_config
    for name in fsdp["fsdp_transformer_layer_cls_to_wrap"].split(","):
        assert hasattr(modeling_qwen3_vl, name), name


# ---------------------------------------------------------------------------- CPU threads
class _FakeAccelerator:
    def __init__(self, device: str, num_processes: int = 1) -> None:
        self.device = torch.device(device)
        self.num_processes = num_processes


def test_cpu_threads_default_to_this_process_share_of_its_cores(recipe, monkeypatch):
    # `accelerate launch` without a CPU config exports OMP_NUM_THREADS=1; 0 uses the cores.
    before = torch.get_num_threads()
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: set(range(6)), raising=False)
    monkeypatch.delenv("LOCAL_WORLD_SIZE", raising=False)
    try:
        assert recipe.set_cpu_threads(0, _FakeAccelerator("cpu")) == 6
        assert torch.get_num_threads() == 6
        monkeypatch.setenv("LOCAL_WORLD_SIZE", "4")
        assert recipe.set_cpu_threads(0, _FakeAccelerator("cpu", num_processes=4)) == 1
        assert recipe.set_cpu_threads(3, _FakeAccelerator("cpu")) == 3
        assert torch.get_num_threads() == 3
        torch.set_num_threads(2)
        assert recipe.set_cpu_threads(0, _FakeAccelerator("meta")) is None
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


def test_negative_cpu_threads_are_refused():
    from read_vla.training.config import ConfigError, TrainConfig

    with pytest.raises(ConfigError, match=r"train.cpu_threads.*must be >= 0, got -1"):
        TrainConfig(max_steps=1, epochs=None, cpu_threads=-1)


def test_help_lists_every_preset_with_its_first_sentence(recipe, capsys):
    with pytest.raises(SystemExit):
        recipe.parse_args(["--help"])
    text = capsys.readouterr().out
    listed = text.split("presets (--config recipes/configs/NAME.yaml):\n")[1].splitlines()
    names = sorted(
        p.stem for p in (REPO / "recipes" / "configs").glob("*.yaml") if not p.stem.startswith(("qa_", "rl_"))
    )
    assert [line.split()[0] for line in listed] == names
    assert (
        "  tiny                         the default demo, `accelerate launch recipes/train_vla.py` with no arguments"
        in listed
    )
    assert all(len(line) <= 132 for line in listed)
