"""Every command and snippet of ``docs/*.md`` runs as written, and the record format is the code's.

The documents run in ``DOCUMENTS`` order, in the working folder the README's run left
(``tests/test_readme.py`` says how each command runs and holds the tables of overridden and
validated-only commands, the docs' entries among them). The record example of
``docs/record_format.md`` is the library's ``EXAMPLE_RECORD`` and a valid record, and its
field table lists every field the schema has.
"""

from __future__ import annotations

import functools
import json
import re
import shlex
from pathlib import Path

import pytest

from read_vla.data.records import EXAMPLE_RECORD, FIELD_GUIDE, record_to_row
from read_vla.data.schema import FIELD_NAMES
from tests.test_readme import (
    REPO,
    VALIDATED,
    Outcome,
    Step,
    assert_outcome,
    fenced_blocks,
    readme_run,
    run_documents,
    session_root,
    steps_of,
    validate,
)

DOCS = REPO / "docs"
ORDER = (
    "field.md",
    "record_format.md",
    "navsim.md",
    "training.md",
    "evaluation.md",
    "results.md",
    "speed.md",
    "gpu.md",
    "development.md",
    "presets.md",
)  # the order they run in, each from the state the ones before left; any other document after them
DOCUMENTS = [DOCS / name for name in ORDER] + sorted(set(DOCS.glob("*.md")) - {DOCS / name for name in ORDER})
RECORD_FORMAT = DOCS / "record_format.md"

NAVSIM_DEVKIT = "needs the NAVSIM devkit and its data (an environment of its own: NAVSIM pins numpy 1.23.4)"
DEMO_HOURS = "a measurement run of the 1,200-step demo or its ablation (minutes to hours); its outputs are quoted beside it"
PLACEHOLDERS = "DATA, MODEL, plans.json and submission.pkl stand for the reader's files; the README runs the same commands on its own"
SUITE = "runs the test suite, which holds this test"
MUTMUT = "mutation testing: hours on 2 cores, run by hand (docs/development.md)"
GPU_CHECK = "the GPU check: `prepare` needs PyPI, `run` a CUDA GPU; bash -n checks the script"

VALIDATED.update(
    {
        "python $NAVSIM_DEVKIT_ROOT/navsim/planning/script/run_pdm_score.py train_test_split=navtest agent=read_vla agent._target_=read_vla.integrations.navsim.ReadVLAAgent +agent.checkpoint=outputs/qwen3vl_2b_navsim/model ...": NAVSIM_DEVKIT,
        "python recipes/ablate.py --config recipes/configs/paper_head.yaml --out outputs/ablation_paper_head": DEMO_HOURS,
        "read-vla evaluate --data DATA --out outputs/eval_baselines": PLACEHOLDERS,
        "read-vla evaluate --data DATA --model MODEL --refine --pdm-version v2 --num-proc 4 --out outputs/eval_v2": PLACEHOLDERS,
        "read-vla refine --trajectories plans.json --data DATA --rule-based-field --out refined.json": PLACEHOLDERS,
        "read-vla refine --trajectories submission.pkl --data DATA --field-model outputs/tiny/model --out refined.pkl": PLACEHOLDERS,
        "read-vla refine --trajectories outputs/tiny/eval/trajectories/model.json --data DATA --rule-based-field --out model_refined.json": PLACEHOLDERS,
        "read-vla evaluate --data outputs/data/synthetic_tiny_v2 --model outputs/tiny/model --num-proc 2 --out outputs/tiny/eval": "the README's Evaluate runs this scoring into the same folder, which is never replaced without --overwrite; here it is the 265-row figure's command",
        "python recipes/ablate.py --suite paper --seeds 3 --out outputs/ablation": DEMO_HOURS,
        "read-vla evaluate --data DATA --model outputs/ablation/runs/read/seed-0/model --baselines  --out outputs/read0_eval": "needs an ablation run's model; "
        + PLACEHOLDERS,
        "read-vla refine --trajectories outputs/read0_eval/trajectories/model.json --data DATA --rule-based-field --out outputs/read0_rule_based.json": "needs the line above's output; "
        + PLACEHOLDERS,
        "python recipes/ablate.py --out outputs/ablation_demo --seeds 3 --variant read --variant no_field --variant=-ndr --variant=-agent --variant rule_based_target": DEMO_HOURS,
        "python recipes/ablate.py --config recipes/configs/paper_head.yaml --seeds 2 --variant read --variant no_field --out outputs/ablation_paper_head": DEMO_HOURS,
        "python recipes/ablate.py --config recipes/configs/paper_head.yaml --seeds 2 --variant read --set model.config.beta_field=0.15 --out outputs/ablation_paper_head_beta015": DEMO_HOURS,
        "python recipes/ablate.py --config recipes/configs/paper_head.yaml --seeds 2 --variant read --set model.config.beta_field=0.05 --out outputs/ablation_paper_head_beta005": DEMO_HOURS,
        "python recipes/ablate.py --config recipes/configs/tiny_bev.yaml --out outputs/ablation_bev --variant read --variant no_field --variant=-ndr --variant=-agent --variant rule_based_target": DEMO_HOURS,
        "python recipes/ablate.py --suite paper --config recipes/configs/paper_head.yaml --seeds 3 --variant read --variant no_field --out outputs/ablation_paper_head": DEMO_HOURS,
        "python recipes/ablate.py --suite paper --config recipes/configs/paper_head.yaml --seeds 3 --variant read --set model.config.beta_field=0.05 --out outputs/ablation_paper_head_beta": DEMO_HOURS,
        "python recipes/ablate.py --suite paper --config recipes/configs/paper_head.yaml --seeds 3 --variant read --variant no_field --set model.config.beta_field=0.15 --out outputs/ablation_paper_head_beta015": DEMO_HOURS,
        "bash benchmarks/gpu_check.sh prepare": GPU_CHECK,
        "bash benchmarks/gpu_check.sh run outputs/gpu_check": GPU_CHECK,
        "OMP_NUM_THREADS=1 pytest -m not slow -q": SUITE,
        "OMP_NUM_THREADS=1 pytest -m slow -q": SUITE,
        "OMP_NUM_THREADS=1 pytest tests/field -q": SUITE,
        "OMP_NUM_THREADS=1 nice -n 19 mutmut run --max-children 1 read_vla.field.losses*": MUTMUT,
        "mutmut results": MUTMUT,
        "mutmut show read_vla.field.losses.x_field_loss__mutmut_89": MUTMUT,
    }
)


@functools.cache
def docs_run(root: Path) -> tuple[Outcome, ...]:
    workdir, _ = readme_run(root)
    return tuple(run_documents(DOCUMENTS, workdir))


DOC_STEPS = [step for path in DOCUMENTS for step in steps_of(path)]


@pytest.fixture(scope="module")
def docs_outcomes(tmp_path_factory) -> dict[str, Outcome]:
    return {outcome.step.id: outcome for outcome in docs_run(session_root(tmp_path_factory))}


@pytest.mark.parametrize("step_id", [step.id for step in DOC_STEPS])
def test_docs_step(step_id, docs_outcomes):
    assert_outcome(docs_outcomes[step_id])


def test_every_document_is_run_and_linked():
    readme = (REPO / "README.md").read_text()
    for name in ORDER:
        assert f"](docs/{name}" in readme, f"the README does not link {name}"
    for path in DOCUMENTS:
        for link in re.findall(r"\]\(([^)#:]+\.md)", path.read_text()):
            assert (path.parent / link).is_file(), f"{path.name} links {link}"


def test_record_example_is_the_documented_one_and_valid(tmp_path):
    from PIL import Image

    (example,) = [code for _, code in fenced_blocks(RECORD_FORMAT, "json")]
    record = json.loads(example)
    assert record == EXAMPLE_RECORD
    assert set(record) == set(FIELD_NAMES) | {"split"}  # every field, nothing else
    image = tmp_path / record["image"]
    image.parent.mkdir(parents=True)
    Image.new("RGB", (512, 288), (90, 90, 90)).save(image)
    row, split = record_to_row(record, tmp_path)
    assert split == "train" and row["agents"]["type"] == ["vehicle", "pedestrian"]


def test_every_record_field_is_documented_in_the_docs_and_in_help():
    text = RECORD_FORMAT.read_text()
    table = text[text.index("| field | required |") :]
    table = table[: table.index("\n\n")]
    for name in (*FIELD_NAMES, "split"):
        assert f"`{name}`" in table, name
        assert re.search(rf"^  {name}\b", FIELD_GUIDE, flags=re.M), name
    required = {line.split("`")[1] for line in table.splitlines()[2:] if "| yes |" in line}
    readme = (REPO / "README.md").read_text()
    assert all(f"`{name}`" in readme for name in required)  # the README names the required ones


MEASURED_IN = (DOCS / "results.md", DOCS / "speed.md")
INLINE_COMMAND = re.compile(
    r"`((?:[A-Z_]+=\S+ )*(?:python (?:benchmarks|recipes|data_prep)/|accelerate launch |read-vla )[^`]*)`"
)


def measurement_commands() -> list[Step]:
    """The commands quoted inline beside the figures they made (three words or more)."""
    found = []
    for path in MEASURED_IN:
        text = path.read_text()
        for match in INLINE_COMMAND.finditer(text):
            words = shlex.split(" ".join(match.group(1).split()))
            env = {}
            while re.fullmatch(r"[A-Z_][A-Z0-9_]*=\S*", words[0]):
                key, value = words.pop(0).split("=", 1)
                env[key] = value
            if len(words) >= 3:
                line = text[: match.start()].count("\n") + 1
                found.append(Step(path.name, line, "bash", " ".join(words), words, env))
    return found


MEASUREMENTS = measurement_commands()


def test_the_figures_quote_their_commands():
    assert len(MEASUREMENTS) >= 20


@pytest.mark.parametrize("step", MEASUREMENTS, ids=[step.id for step in MEASUREMENTS])
def test_a_quoted_measurement_command_still_parses(step, monkeypatch):
    """A figure's command, as quoted, is accepted by today's parsers and presets (not run:
    each is a measurement of minutes to hours)."""
    monkeypatch.chdir(REPO)
    outcome = validate(step)
    assert not outcome.error, f"{step.id}: {outcome.error}"
