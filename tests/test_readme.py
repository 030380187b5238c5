"""Every command and snippet of the README runs as written, in order.

The README's ```python blocks and ```bash commands run one after another in one temporary
working folder that stands for the repository root (``recipes``, ``data_prep``,
``benchmarks`` and ``tests`` linked in), each from the state the ones before it left: the
set-up command's ``outputs/tiny/model``, the debug run's ``outputs/debug`` and ``try/``
images, the records written under ``my_logs``. ``tests/test_docs.py`` then runs ``docs/*.md``
the same way, from the state the README left.

How a command runs:

- ``accelerate launch ...``: accelerate's own launcher parses and validates the line (its
  "values were not passed" warning is recorded) and builds the one-process command and
  environment it would start; that command runs in this process under that environment.
- ``read-vla ...`` and ``python SCRIPT ...``: in this process (the same entry points as the
  console script and ``python``), so the imports are paid once.
- ``pip install ...``: checked to be one of the documented installs of ``pyproject.toml``,
  not run.
- anything else (``cp``, ...): ``bash -c``.

Nothing is skipped silently. A command runs as written, or is in ``OVERRIDDEN`` (run with a
smaller size, and why), or in ``VALIDATED`` (needs data, GPUs, a network or hours that a test
does not have: its arguments are checked by the program's own parser instead, and why).
Every run asserts exit status 0, no traceback, and no launcher warning but where
``LAUNCHER_WARNS`` documents one.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import importlib.util
import io
import logging
import os
import re
import runpy
import shlex
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import pytest
import tomllib

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"
LINKED = ("recipes", "data_prep", "benchmarks", "tests")  # what the commands read from the repository root
LAUNCHER_WARNING = "were not passed to `accelerate launch`"

SET_UP = "pip install -e . && accelerate launch recipes/train_vla.py"
TEST_COMMAND = 'pip install -e ".[dev]" && pytest'

# ---------------------------------------------------------------------------- the tables
# The command as written -> (the command run instead, why). Sizes only: the same program,
# preset and outputs, fewer steps or scenes.
TINY_SMALL = (
    "--set train.max_steps=2 --set data.num_scenes=24 --set data.build_num_proc=1 "
    "--set train.field_compile=false --set eval.pdm_num_proc=1"
)
OVERRIDDEN = {
    "accelerate launch recipes/train_vla.py": (
        f"accelerate launch recipes/train_vla.py {TINY_SMALL}",
        "the 1,200-step demo on 2000 scenes (9 min): 2 steps on 24 scenes, one process for the build and "
        "the scorer and no compiling build, train, export and evaluate the same way, and leave "
        "outputs/tiny/model and outputs/data/synthetic_tiny_v2 for the commands after it",
    ),
    "python data_prep/build_synthetic.py --num-scenes 2000 --seed 0 --out data/synthetic": (
        "python data_prep/build_synthetic.py --num-scenes 24 --seed 0 --out data/synthetic",
        "2000 scenes take about a minute; 24 give the same folder layout and splits",
    ),
}

WALKTHROUGH = "run as written by tests/data/navsim/test_walkthrough.py, which checks its outputs"
NAVSIM_DATA = "needs NAVSIM's data and devkit ($NAVSIM_DEVKIT_ROOT, OpenScene logs, nuPlan maps)"
GPU = "needs CUDA GPUs (the GPU check in docs/gpu.md runs these configurations)"
NAVSIM_2B = "trains Qwen3-VL-2B on NAVSIM: needs the real weights, the dataset and GPUs"
# The command as written -> why it is not run. Each is still checked: launch lines by
# accelerate's launcher (and no warning), recipe arguments by the recipe's parser and every
# `--set` key against its config, other scripts by their own argparse parser.
VALIDATED = {
    "pytest": "the whole test suite, which holds this test; CI runs this line through .ci/run",
    "accelerate launch --config_file recipes/accelerate/cpu.yaml --num_cpu_threads_per_process 1 recipes/train_vla.py --config recipes/configs/tiny_bev.yaml": "400 steps of the top-down preset (about 8 min)",
    "accelerate launch --config_file recipes/accelerate/cpu.yaml --num_cpu_threads_per_process 1 recipes/train_vla.py --resume auto": "continues outputs/tiny to the preset's 1,200 steps (9 min)",
    "F=$NAVSIM_DEVKIT_ROOT/navsim/planning/script/config/common/train_test_split/scene_filter": NAVSIM_DATA,
    "python data_prep/build_navsim.py --split trainval --tokens $F/navtrain.yaml --val-fraction 0.02 --num-proc 16 --out outputs/data/navsim_navtrain": NAVSIM_DATA,
    "python data_prep/build_navsim.py --split test --tokens $F/navtest.yaml --num-proc 16 --out outputs/data/navsim_navtest": NAVSIM_DATA,
    "python data_prep/build_navsim.py --merge outputs/data/navsim_navtrain outputs/data/navsim_navtest --out outputs/data/navsim": NAVSIM_DATA,
    "accelerate launch --config_file recipes/accelerate/multi_gpu.yaml recipes/train_vla.py --config recipes/configs/qwen3vl_2b_navsim.yaml": NAVSIM_2B,
    "read-vla evaluate --data outputs/data/navsim --split test --model outputs/qwen3vl_2b_navsim/model --pdm-version v2 --num-proc 16 --out outputs/eval_navtest": NAVSIM_DATA,
    "python data_prep/build_navsim.py --data-root tests/data/navsim/sample --split mini --maps-root tests/data/navsim/sample/maps --out outputs/data/navsim_sample": WALKTHROUGH,
    "read-vla evaluate --data outputs/data/navsim_sample --out outputs/eval_sample": WALKTHROUGH,
    "read-vla evaluate --data outputs/data/navsim_sample --model outputs/tiny/model --limit 4 --pdm-version v2 --refine --out outputs/eval_sample_v2": WALKTHROUGH,
    "read-vla refine --trajectories outputs/eval_sample/trajectories/constant_velocity.json --data outputs/data/navsim_sample --rule-based-field --out outputs/refined_cv.json": WALKTHROUGH,
    "python recipes/ablate.py --suite paper --seeds 3 --out outputs/ablation": "every row on 3 seeds of the 1,200-step demo (hours)",
    "python recipes/ablate.py --suite paper --seeds 3 --out outputs/ablation --resume": "continues the run above (hours)",
    "python recipes/ablate.py --suite paper --out outputs/ablation --variant=-agent --seed 1": "one 1,200-step training and its scoring (10 min); tests/recipes/test_ablate.py runs the quick suite",
    "accelerate launch --config_file recipes/accelerate/cpu.yaml --num_cpu_threads_per_process 1 recipes/train_qa.py": "qa_tiny: 3,000 steps on 6,000 scenes (a quarter of an hour or more); the qa_debug line before it runs the same recipe",
    "accelerate launch --config_file recipes/accelerate/cpu.yaml --num_cpu_threads_per_process 1 recipes/train_vla.py --set model.base=outputs/qa_tiny/model": "the 1,200-step demo on qa_tiny's model (9 min), which the line before makes",
    "accelerate launch --config_file recipes/accelerate/single_gpu.yaml recipes/train_vla.py --config recipes/configs/qwen3vl_2b_navsim.yaml --set data.path=DATA": NAVSIM_2B,
    "accelerate launch --config_file recipes/accelerate/multi_gpu.yaml recipes/train_vla.py --config recipes/configs/qwen3vl_2b_navsim.yaml --set data.path=DATA": NAVSIM_2B,
    "accelerate launch --config_file recipes/accelerate/fsdp.yaml recipes/train_vla.py --config recipes/configs/qwen3vl_2b_navsim.yaml": GPU,
    "accelerate launch --config_file recipes/accelerate/deepspeed_zero2.yaml recipes/train_vla.py --config recipes/configs/qwen3vl_2b_navsim.yaml": GPU,
    "accelerate launch --config_file recipes/accelerate/multi_node.yaml --num_machines 2 --machine_rank 0 --main_process_ip HOST recipes/train_vla.py --config recipes/configs/qwen3vl_2b_navsim.yaml": "needs two GPU machines",
    "accelerate launch --config_file recipes/accelerate/single_gpu.yaml recipes/train_qa.py --config recipes/configs/qa_qwen3vl_2b_navsim.yaml --set data.scenes=outputs/data/navsim": NAVSIM_2B,
    "accelerate launch --config_file recipes/accelerate/cpu.yaml --num_cpu_threads_per_process 1 recipes/train_rl.py": "rl_tiny: 200 GRPO steps from the demo's planner (minutes); the rl_debug line before it runs the same recipe",
    "ACCELERATE_USE_CPU=1 accelerate launch --multi_gpu --num_processes 2 --num_machines 1 --mixed_precision no --dynamo_backend no recipes/train_vla.py": "the 1,200-step demo in two processes (15 min); tests/recipes/test_train_vla.py runs two gloo processes on the debug preset",
}

# Launch lines that print accelerate's "values were not passed" warning, and why they keep it.
LAUNCHER_WARNS = {
    "accelerate launch recipes/train_vla.py": (
        "the set-up command is the project's contract and names no config; accelerate warns whenever "
        "no --config_file is given and no default config exists under $HF_HOME/accelerate, which a "
        "fresh machine lacks and which nothing here writes into the user's home"
    ),
}


# ---------------------------------------------------------------------------- reading documents
@dataclass
class Step:
    """One thing a document asks to run: a python block or one shell command."""

    document: str
    line: int
    kind: str  # "python" or "bash"
    text: str  # the code, or the command as written on one line
    words: list[str] = field(default_factory=list)
    env: dict[str, str] = field(default_factory=dict)

    @property
    def id(self) -> str:
        head = self.text.splitlines()[0] if self.kind == "python" else self.text
        return f"{self.document}:{self.line}:{head[:60]}"


def fenced_blocks(path: Path, language: str) -> list[tuple[int, str]]:
    """``(line, code)`` of every fenced block of ``language`` in ``path``."""
    text = path.read_text()
    found = []
    for match in re.finditer(rf"^```{language}\n(.*?)^```", text, flags=re.S | re.M):
        found.append((text[: match.start()].count("\n") + 2, match.group(1)))
    return found


def split_commands(block: str) -> list[tuple[int, list[str]]]:
    """``(line offset, words)`` of each command of a bash block: continuations joined,
    comments dropped, ``&&`` chains split."""
    commands = []
    lines = block.split("\n")
    start, logical = 0, ""
    for offset, line in enumerate(lines):
        if not logical:
            start = offset
        if line.endswith("\\"):
            logical += line[:-1] + " "
            continue
        logical += line
        words = shlex.split(logical, comments=True)
        logical = ""
        while words:
            cut = words.index("&&") if "&&" in words else len(words)
            commands.append((start, words[:cut]))
            words = words[cut + 1 :]
    return commands


def steps_of(path: Path) -> list[Step]:
    """Every python block and bash command of a document, in the document's order."""
    name = path.relative_to(REPO).as_posix()
    found = []
    for language in ("python", "bash"):
        for line, code in fenced_blocks(path, language):
            if language == "python":
                found.append(Step(name, line, "python", code))
                continue
            for offset, words in split_commands(code):
                env = {}
                while words and re.fullmatch(r"[A-Z_][A-Z0-9_]*=\S*", words[0]) and len(words) > 1:
                    key, value = words.pop(0).split("=", 1)
                    env[key] = value
                text = " ".join([*(f"{k}={v}" for k, v in env.items()), *words])
                found.append(Step(name, line + offset, "bash", text, words, env))
    return sorted(found, key=lambda step: step.line)


# ---------------------------------------------------------------------------- running
class _Parsed(BaseException):
    """Raised by the patched ``ArgumentParser.parse_args``: the arguments were accepted."""


@contextlib.contextmanager
def only_parsing():
    """Let a script parse its arguments with its own parser, then stop it before it runs."""
    original = argparse.ArgumentParser.parse_args

    def parse_args(self, args=None, namespace=None):
        raise _Parsed(original(self, args, namespace))

    argparse.ArgumentParser.parse_args = parse_args
    try:
        yield
    finally:
        argparse.ArgumentParser.parse_args = original


def load_recipe(path: Path):
    sys.path.insert(0, str(path.parent)) if str(path.parent) not in sys.path else None
    name = f"_docs_{path.stem}"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, path)
        sys.modules[name] = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(sys.modules[name])
    return sys.modules[name]


def check_arguments(words: list[str]) -> None:
    """Parse ``python SCRIPT ARGS`` (or ``read-vla ARGS``) with the program's own parser.

    The training recipes also resolve their configuration: the preset loads and every
    ``--set`` key and value is checked against it.
    """
    if words[0] == "read-vla":
        from read_vla.cli import build_parser

        build_parser().parse_args(words[1:])
        return
    script, argv = Path(words[1]), words[2:]
    assert script.is_file(), f"{script} does not exist"
    if script.parent.name == "recipes" and script.stem in ("train_vla", "train_qa", "train_rl"):
        recipe = load_recipe(script.resolve())
        recipe.resolve_config(recipe.parse_args(argv))
        return
    with only_parsing(), contextlib.redirect_stdout(io.StringIO()), swapped_argv([str(script), *argv]):
        try:
            runpy.run_path(str(script), run_name="__main__")
        except _Parsed:
            return
    raise AssertionError(f"{script} ran without parsing its arguments")


@contextlib.contextmanager
def swapped_argv(argv: list[str]):
    saved_argv, saved_path = sys.argv, list(sys.path)
    sys.argv = argv
    sys.path.insert(0, str(Path(argv[0]).resolve().parent))
    try:
        yield
    finally:
        sys.argv, sys.path[:] = saved_argv, saved_path


def launch_plan(words: list[str], env: dict[str, str]):
    """What ``accelerate launch`` makes of ``words``: ``(args, warning text)``, parsed and
    validated by accelerate's own launcher, as on a fresh machine: no default config and no
    ``OMP_NUM_THREADS`` but what the command line sets."""
    import accelerate.commands.launch as launch

    records = io.StringIO()
    handler = logging.StreamHandler(records)
    logger = logging.getLogger(launch.__name__)
    logger.addHandler(handler)
    saved_default = launch.default_config_file
    launch.default_config_file = str(REPO / "no-such-folder" / "default_config.yaml")
    # A fresh shell: no OMP_NUM_THREADS (accelerate announces the thread count it picks without it).
    saved_env = {key: os.environ.get(key) for key in {*env, "OMP_NUM_THREADS"}}
    os.environ.pop("OMP_NUM_THREADS", None)
    os.environ.update(env)
    try:
        args = launch.launch_command_parser().parse_args(words[2:])
        args, _, _ = launch._validate_launch_command(args)
    finally:
        launch.default_config_file = saved_default
        logger.removeHandler(handler)
        for key, value in saved_env.items():
            os.environ.pop(key, None) if value is None else os.environ.__setitem__(key, value)
    return args, records.getvalue()


def launch(words: list[str], env: dict[str, str]) -> tuple[int, str, str]:
    """Run an ``accelerate launch`` line of one process: ``(status, output, launcher warning)``.

    The launcher builds the command and environment it would start (``python SCRIPT ARGS``
    with its ``ACCELERATE_*`` variables); the script then runs in this process under that
    environment, with accelerate's state, torch's thread count and the signal handlers
    restored afterwards, so torch and transformers are imported once for every launch. It runs
    on one core (this process's CPU affinity, from which the recipe takes its thread count), as
    the recipe tests run one thread per process: on a shared 2-core machine two threads stall
    each other.
    """
    import signal

    import accelerate.commands.launch as launcher
    import torch
    from accelerate.state import AcceleratorState

    args, warning = launch_plan(words, env)
    assert not (args.multi_gpu or args.use_fsdp or args.use_deepspeed), "a test runs one process only"
    command, process_env = launcher.prepare_simple_launcher_cmd_env(args)
    process_env.update(env)
    changed = {key: value for key, value in process_env.items() if os.environ.get(key) != value}
    saved_env = {key: os.environ.get(key) for key in changed}
    saved_handlers = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    threads = torch.get_num_threads()
    cores = os.sched_getaffinity(0)
    os.sched_setaffinity(0, {min(cores)})  # one core: two threads stall each other on a loaded machine
    os.environ.update(changed)
    AcceleratorState._reset_state(reset_partial_state=True)
    try:
        status, output = run_in_process(["python", *command[1:]])
    finally:
        AcceleratorState._reset_state(reset_partial_state=True)
        os.sched_setaffinity(0, cores)
        torch.set_num_threads(threads)
        for sig, handler in saved_handlers.items():
            signal.signal(sig, handler)
        for key, value in saved_env.items():
            os.environ.pop(key, None) if value is None else os.environ.__setitem__(key, value)
    return status, warning + output, warning


def run_in_process(words: list[str]) -> tuple[int, str]:
    """``read-vla ARGS`` or ``python SCRIPT ARGS`` in this process: ``(status, output)``."""
    output = io.StringIO()
    status = 0
    with contextlib.redirect_stdout(output), contextlib.redirect_stderr(output):
        if words[0] == "read-vla":
            from read_vla.cli import main

            status = main(words[1:])
        else:
            with swapped_argv(words[1:]):
                try:
                    runpy.run_path(words[1], run_name="__main__")
                except SystemExit as stop:
                    status = stop.code if isinstance(stop.code, int) else (0 if stop.code is None else 1)
    return status or 0, output.getvalue()


def documented_installs() -> set[str]:
    extras = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    return {"pip install -e ."} | {f"pip install -e .[{name}]" for name in extras}


@dataclass
class Outcome:
    step: Step
    action: str  # "run", "overridden", "validated", "pip"
    status: int = 0
    output: str = ""
    warning: str = ""
    error: str = ""
    seconds: float = 0.0


def run_step(step: Step, cwd: Path) -> Outcome:
    start = time.perf_counter()
    outcome = _run_step(step, cwd)
    outcome.seconds = time.perf_counter() - start
    return outcome


def _run_step(step: Step, cwd: Path) -> Outcome:
    """Run (or check) one step in ``cwd``; never raises, the outcome says what happened."""
    if step.kind == "python":
        outcome = Outcome(step, "run")
        try:
            output = io.StringIO()
            with contextlib.redirect_stdout(output):
                exec(compile(step.text, f"{step.document}:{step.line}", "exec"), {"__name__": "__docs__"})
            outcome.output = output.getvalue()
        except Exception as error:  # reported by the test of this step
            outcome.error = f"{type(error).__name__}: {error}"
        return outcome
    words, text = list(step.words), step.text
    if words[:2] == ["pip", "install"]:
        outcome = Outcome(step, "pip")
        if text not in documented_installs():
            outcome.error = (
                f"not a documented install: {text} (pyproject.toml's extras: {sorted(documented_installs())})"
            )
        return outcome
    if text in VALIDATED:
        return validate(step)
    action = "run"
    if text in OVERRIDDEN:
        action, words = "overridden", shlex.split(OVERRIDDEN[text][0])
    outcome = Outcome(step, action)
    try:
        if words[:2] == ["accelerate", "launch"]:
            outcome.status, outcome.output, outcome.warning = launch(words, step.env)
        elif words[0] in ("read-vla", "python"):
            outcome.status, outcome.output = run_in_process(words)
        else:
            result = subprocess.run(
                text, shell=True, executable="/bin/bash", cwd=cwd, capture_output=True, text=True
            )
            outcome.status, outcome.output = result.returncode, result.stdout + result.stderr
    except Exception as error:
        outcome.error = f"{type(error).__name__}: {error}"
    return outcome


def validate(step: Step) -> Outcome:
    """Check a command that is not run, with the program's own parser."""
    outcome = Outcome(step, "validated")
    words = step.words
    try:
        if not words:  # a shell assignment alone (F=...)
            return outcome
        if words[:2] == ["accelerate", "launch"]:
            args, outcome.warning = launch_plan(words, step.env)
            script = [args.training_script, *args.training_script_args]
            check_arguments(["python", *script])
        elif words[0] == "read-vla" or (words[0] == "python" and not words[1].startswith("$")):
            check_arguments(words)
        elif words[0] == "bash":
            subprocess.run(["bash", "-n", words[1]], check=True)
        elif words[0] == "pytest":
            assert all(
                (REPO / word).exists() for word in words[1:] if not word.startswith("-") and "/" in word
            )
        elif words[0] in ("mutmut", "nice"):
            assert "mutmut" in tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]
    except (Exception, SystemExit) as error:
        outcome.error = f"{type(error).__name__}: {error}"
    return outcome


def prepare_workdir(root: Path) -> Path:
    root.mkdir(parents=True, exist_ok=True)
    for name in LINKED:
        (root / name).symlink_to(REPO / name)
    return root


def run_documents(paths: list[Path], cwd: Path) -> list[Outcome]:
    """Every step of ``paths``, in order, in ``cwd``."""
    saved = Path.cwd()
    os.chdir(cwd)
    try:
        return [run_step(step, cwd) for path in paths for step in steps_of(path)]
    finally:
        os.chdir(saved)


@functools.cache
def readme_run(root: Path) -> tuple[Path, tuple[Outcome, ...]]:
    """The README run once per session (``tests/test_docs.py`` continues from its folder)."""
    workdir = prepare_workdir(root / "repository")
    return workdir, tuple(run_documents([README], workdir))


def session_root(tmp_path_factory) -> Path:
    return tmp_path_factory.getbasetemp() / "documents"


def assert_outcome(outcome: Outcome) -> None:
    """What every step must meet: no error, status 0, no traceback, no unexplained warning."""
    where = f"{outcome.step.id} ({outcome.action})"
    assert not outcome.error, f"{where}: {outcome.error}\n{outcome.output[-3000:]}"
    assert outcome.status == 0, f"{where}: exit {outcome.status}\n{outcome.output[-3000:]}"
    assert "Traceback (most recent call last)" not in outcome.output, f"{where}\n{outcome.output[-3000:]}"
    warns = LAUNCHER_WARNING in outcome.warning or LAUNCHER_WARNING in outcome.output
    documented = outcome.step.text in LAUNCHER_WARNS
    assert warns == documented, (
        f"{where}: accelerate's launcher warning {'printed' if warns else 'no longer printed'}; "
        "LAUNCHER_WARNS lists the lines that print it"
    )


# ---------------------------------------------------------------------------- tests
README_STEPS = steps_of(README)


@pytest.fixture(scope="module")
def readme_outcomes(tmp_path_factory) -> dict[str, Outcome]:
    _, outcomes = readme_run(session_root(tmp_path_factory))
    return {outcome.step.id: outcome for outcome in outcomes}


@pytest.mark.parametrize("step_id", [step.id for step in README_STEPS])
def test_readme_step(step_id, readme_outcomes):
    assert_outcome(readme_outcomes[step_id])


def test_the_readme_is_a_guide_with_its_set_up_commands():
    text = README.read_text()
    assert len(text.splitlines()) <= 400
    lines = text.splitlines()
    assert SET_UP in lines and TEST_COMMAND in lines
    assert sum(step.kind == "python" for step in README_STEPS) >= 4
    for link in re.findall(r"\]\((docs/[^)#]+)", text):
        assert (REPO / link).is_file(), link


def test_ci_runs_the_readmes_test_command_verbatim():
    ci = (REPO / ".ci" / "run").read_text().splitlines()
    assert TEST_COMMAND in ci


def test_every_table_entry_names_a_documented_command():
    from tests.test_docs import DOCUMENTS

    written = {step.text for path in [README, *DOCUMENTS] for step in steps_of(path)}
    for table in (OVERRIDDEN, VALIDATED, LAUNCHER_WARNS):
        stale = set(table) - written
        assert not stale, f"entries for commands no document holds: {sorted(stale)}"


def test_overrides_change_sizes_only():
    """An override runs the same program with the same arguments, plus or minus sizes."""
    for written, (instead, why) in OVERRIDDEN.items():
        before, after = shlex.split(written), shlex.split(instead)
        assert after[:3] == before[:3] and why, written
        kept = [word for word in before if not word.isdigit()]
        assert all(word in after for word in kept), written


def test_the_runner_splits_commands_as_bash_does():
    block = "A=1 read-vla x --y \"a b\" \\\n    --z ''   # note\npip install -e . && pytest -q\n"
    commands = split_commands(block)
    assert commands == [
        (0, ["A=1", "read-vla", "x", "--y", "a b", "--z", ""]),
        (2, ["pip", "install", "-e", "."]),
        (2, ["pytest", "-q"]),
    ]


def test_a_wrong_argument_fails_validation():
    """The validation would catch a mistyped option or --set key (a check that cannot fail is none)."""
    bad = [
        Step("x", 1, "bash", "", ["read-vla", "evaluate", "--dataa", "d"]),
        Step("x", 1, "bash", "", ["python", "recipes/ablate.py", "--sweet", "paper"]),
        Step(
            "x",
            1,
            "bash",
            "",
            [
                "accelerate",
                "launch",
                "--config_file",
                "recipes/accelerate/cpu.yaml",
                "recipes/train_vla.py",
                "--set",
                "train.max_stepz=2",
            ],
        ),
    ]
    saved = Path.cwd()
    os.chdir(REPO)
    try:
        with contextlib.redirect_stderr(io.StringIO()):
            outcomes = [validate(step) for step in bad]
    finally:
        os.chdir(saved)
    assert all(outcome.error for outcome in outcomes), [outcome.error for outcome in outcomes]
    assert "max_stepz" in outcomes[2].error
