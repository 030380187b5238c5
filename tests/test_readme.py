"""Every python snippet of the README runs as written, and its record example is a valid record.

Each ```python block runs in a fresh namespace, in a temporary folder that holds what the
README says exists at that point: ``outputs/tiny/model`` (a tiny random planner standing in
for the trained one the tiny preset exports) and a ``front.png`` camera image. No snippet
is exempt.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from read_vla.data.records import EXAMPLE_RECORD, FIELD_GUIDE, record_to_row
from read_vla.data.schema import FIELD_NAMES

README = Path(__file__).resolve().parents[1] / "README.md"


def blocks(language: str) -> list[tuple[int, str]]:
    """``(line, code)`` of every fenced block of ``language`` in the README."""
    text = README.read_text()
    found = []
    for match in re.finditer(rf"^```{language}\n(.*?)^```", text, flags=re.S | re.M):
        found.append((text[: match.start()].count("\n") + 1, match.group(1)))
    return found


PYTHON = blocks("python")


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    from read_vla.model import ReadVLAForPlanning
    from read_vla.testing import make_tiny_base
    from tests.model.conftest import random_image, tiny_config

    root = tmp_path_factory.mktemp("readme")
    model = ReadVLAForPlanning.from_base(make_tiny_base(root / "base"), tiny_config())
    model.save_pretrained(root / "outputs" / "tiny" / "model")
    random_image(3).save(root / "front.png")
    return root


def test_the_readme_has_python_snippets():
    assert len(PYTHON) >= 4


@pytest.mark.parametrize("line, code", PYTHON, ids=[f"line-{line}" for line, _ in PYTHON])
def test_python_snippet_runs(line, code, workdir, monkeypatch):
    monkeypatch.chdir(workdir)
    exec(compile(code, f"README.md:{line}", "exec"), {"__name__": f"readme_line_{line}"})


def test_record_example_is_the_documented_one_and_valid(tmp_path):
    from PIL import Image

    (example,) = [code for _, code in blocks("json")]
    record = json.loads(example)
    assert record == EXAMPLE_RECORD
    assert set(record) == set(FIELD_NAMES) | {"split"}  # every field, nothing else
    image = tmp_path / record["image"]
    image.parent.mkdir(parents=True)
    Image.new("RGB", (512, 288), (90, 90, 90)).save(image)
    row, split = record_to_row(record, tmp_path)
    assert split == "train" and row["agents"]["type"] == ["vehicle", "pedestrian"]


def test_every_record_field_is_documented_in_the_readme_and_in_help():
    text = README.read_text()
    table = text[text.index("| field | required |") :]
    table = table[: table.index("\n\n")]
    for name in (*FIELD_NAMES, "split"):
        assert f"`{name}`" in table, name
        assert re.search(rf"^  {name}\b", FIELD_GUIDE, flags=re.M), name
