"""The README's walk-through on the NAVSIM sample runs as written.

The ```bash block after ``<!-- navsim-walkthrough -->`` is split into commands (``\\``
continuations joined, ``#`` comments dropped) and each runs in-process, in a temporary folder
that holds what the commands expect: ``tests/data/navsim/sample`` (the sample beside this
file) and ``outputs/tiny/model`` (a tiny random planner standing in for the demo's model).
The worst-scene figures are not drawn (the CLI's own tests draw them).
"""

from __future__ import annotations

import json
import re
import shlex
from pathlib import Path

from .conftest import REPO, _require_sample
from .test_build import load_script

MARKER = "<!-- navsim-walkthrough -->"


def walkthrough_commands() -> list[list[str]]:
    text = (REPO / "README.md").read_text()
    block = re.search(r"```bash\n(.*?)^```", text[text.index(MARKER) :], flags=re.S | re.M).group(1)
    commands = []
    for line in block.replace("\\\n", " ").splitlines():
        words = shlex.split(line, comments=True)
        if words:
            commands.append(words)
    return commands


def test_the_walkthrough_builds_evaluates_and_refines(tiny_planner, tmp_path, monkeypatch, capsys):
    import read_vla.cli.evaluate as cli_evaluate
    from read_vla.cli import main

    drawn = []  # the worst-scene figures are tested with the CLI; here they would only cost time
    monkeypatch.setattr(cli_evaluate, "_draw_worst", lambda *args, **kwargs: drawn.append(args))

    (tmp_path / "tests" / "data" / "navsim").mkdir(parents=True)
    (tmp_path / "tests" / "data" / "navsim" / "sample").symlink_to(_require_sample())
    (tmp_path / "outputs" / "tiny").mkdir(parents=True)
    (tmp_path / "outputs" / "tiny" / "model").symlink_to(tiny_planner)
    monkeypatch.chdir(tmp_path)
    commands = walkthrough_commands()
    assert [c[:2] for c in commands] == [
        ["python", "data_prep/build_navsim.py"],
        ["read-vla", "evaluate"],
        ["read-vla", "evaluate"],
        ["read-vla", "refine"],
    ]
    for words in commands:
        if words[0] == "python":
            assert load_script().main([*words[2:], "--no-progress"]) == 0, words
        else:
            assert main([*words[1:], "--quiet"]) == 0, words
    printed = capsys.readouterr().out
    assert "wrote 19 scenes to outputs/data/navsim_sample (train 19)" in printed
    assert "PDMS (v1) on 19 scenes of split 'train' of outputs/data/navsim_sample" in printed
    assert "EPDMS (v2) on 4 scenes of split 'train' of outputs/data/navsim_sample" in printed
    v2 = json.loads(Path("outputs/eval_sample_v2/eval_results.json").read_text())
    assert {"model", "model+refine", "expert", "expert+refine"} <= set(v2["planners"])
    refined = json.loads(Path("outputs/refined_cv.json").read_text())
    assert len(refined) == 19 and len(drawn) == 2
