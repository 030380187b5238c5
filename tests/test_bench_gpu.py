"""benchmarks/bench_gpu.py on CPU at the tiny shape: one table and a JSON with every figure."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


@pytest.fixture(scope="module")
def bench_gpu():
    sys.path.insert(0, str(BENCHMARKS))
    try:
        import bench_gpu

        yield bench_gpu
    finally:
        sys.path.remove(str(BENCHMARKS))


def _finite_positive(value) -> bool:
    return isinstance(value, (int, float)) and math.isfinite(value) and value > 0


@pytest.fixture(scope="module")
def tiny_run(bench_gpu, tmp_path_factory):
    """``(result, printed table, json path)`` of one tiny CPU run (shared by the tests below)."""
    import contextlib
    import io

    out = tmp_path_factory.mktemp("bench_gpu") / "bench_gpu.json"
    argv = ["--shape", "tiny", "--device", "cpu", "--batch", "1", "--plan-batch", "2", "--field-batch", "1"]
    argv += ["--repeats", "1", "--decode-tokens", "3", "--json", str(out)]
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        assert bench_gpu.main(argv) == 0
    return json.loads(out.read_text()), printed.getvalue(), out


def test_tiny_run_prints_the_table_and_writes_every_figure(tiny_run):
    result, printed, out = tiny_run
    assert result["errors"] == {}

    assert result["shape"] == "tiny" and result["device_type"] == "cpu"
    assert result["parameters"]["total"] > result["parameters"]["trainable"] > 0
    assert result["parameters"]["lora"] > 0 and result["image_tokens"] == 144

    assert [r["gradient_checkpointing"] for r in result["train"]] == [False, True]
    for run in result["train"]:
        assert run["batch"] == 1 and run["tokens_per_batch"] == result["prompt_tokens"]
        assert set(run["variants"]) == {"READ", "beta 0", "no field", "backbone", "field part"}
        for figures in run["variants"].values():
            assert set(figures) == {"step_s", "tokens_per_s", "samples_per_s", "peak_memory_gib"}
            assert all(_finite_positive(v) for v in figures.values())
        read = run["variants"]["READ"]
        assert read["samples_per_s"] == pytest.approx(1 / read["step_s"])
        assert read["tokens_per_s"] == pytest.approx(result["prompt_tokens"] / read["step_s"])
        assert set(run["ratios"]) == {
            "read_over_beta0",
            "read_over_no_field",
            "field_part_over_no_field",
            "read_samples_over_backbone",
        }
        assert all(_finite_positive(v) for v in run["ratios"].values())

    assert [p["batch"] for p in result["planning"]] == [1, 2]
    for plan in result["planning"]:
        assert plan["new_tokens"] == 3 and plan["text_prompt_tokens"] < plan["prompt_tokens"]
        for key in ("plan_s", "prefill_s", "decode_s", "plan_over_prefill", "decode_over_plan"):
            assert _finite_positive(plan[key]), key

    field = result["field"]
    assert field["batch"] == 1 and field["grid"] == [8, 20, 16]
    # sample_grid agrees with the dense reference within the stated truncation bound
    assert field["within_bound"] and field["max_relative_error"] <= field["tolerance"] == 5e-5
    assert "within the bound 5e-05" in printed
    for key in (
        "losses_fwd_bwd_s",
        "baseline_losses_fwd_bwd_s",
        "sample_grid_s",
        "dense_field_s",
        "dense_over_sample_grid",
        "query_s",
        "dense_over_query",
    ):
        assert _finite_positive(field[key]), key

    full = result["full"]
    assert full["batch"] == 1 and full["trainable_parameters"] > result["parameters"]["trainable"]
    assert _finite_positive(full["peak_memory_gib"]) and _finite_positive(full["step_s"])

    assert len(result["targets"]) == 4
    assert all(set(t) == {"target", "value", "met"} for t in result["targets"])

    # The table: header, one row per figure, the targets, and where the JSON went.
    lines = printed.splitlines()
    header = next(i for i, line in enumerate(lines) if line.startswith("section"))
    for column in ("measure", "batch", "ms", "tokens/s", "samples/s", "peak GiB", "ratio"):
        assert column in lines[header]
    rows = [line for line in lines[header + 1 :] if line.split(" ")[0] in ("train", "full", "plan", "field")]
    assert len(rows) == 2 * 5 + 1 + 2 * 3 + 3
    assert sum("READ samples/s" in row for row in rows) == 2
    assert "targets (they apply to the 2B shape on a GPU):" in printed
    assert f"wrote {out}" in printed


def test_a_failed_section_is_reported_and_the_others_kept(bench_gpu, tiny_run):
    result = json.loads(json.dumps(tiny_run[0]))
    result["train"] = result["train"][1:]  # the run without checkpointing failed
    result["full"] = None
    result["errors"] = {"full fine-tuning step": "OutOfMemoryError: CUDA out of memory"}
    result["targets"] = bench_gpu.verdicts(result)
    assert len(result["targets"]) == 4  # judged on the checkpointed run that remains
    text = bench_gpu.report(result)
    assert "FAILED full fine-tuning step: OutOfMemoryError: CUDA out of memory" in text
    assert "GC off" not in text and "GC on" in text and "full fine-tuning step (llm" not in text
    result["planning"] = []
    assert len(bench_gpu.verdicts(result)) == 2


def test_existing_json_is_never_overwritten_unasked(bench_gpu, tmp_path):
    out = tmp_path / "bench_gpu.json"
    out.write_text("{}")
    with pytest.raises(SystemExit):
        bench_gpu.parse_args(["--json", str(out)])
    assert out.read_text() == "{}"
    assert bench_gpu.parse_args(["--json", str(out), "--overwrite"]).overwrite


def test_missing_shape_file_is_one_clear_error(bench_gpu, tmp_path, capsys):
    assert (
        bench_gpu.main(["--shape", "2b", "--device", "cpu", "--shape-file", str(tmp_path / "none.json")]) == 2
    )
    assert "no Qwen3-VL-2B shape file" in capsys.readouterr().err


# ---------------------------------------------------------------------------- gpu_check.sh
GPU_CHECK = BENCHMARKS / "gpu_check.sh"


def _gpu_check(*args, env=None):
    return subprocess.run(
        ["bash", str(GPU_CHECK), *args],
        capture_output=True,
        text=True,
        env={**os.environ, **(env or {})},
        timeout=60,
    )


def test_gpu_check_without_a_mode_prints_its_usage():
    done = _gpu_check()
    assert done.returncode == 2
    assert "gpu_check.sh prepare" in done.stdout and "gpu_check.sh run RESULTS_DIR" in done.stdout


def test_gpu_check_never_overwrites_a_results_folder(tmp_path):
    (tmp_path / "summary.txt").write_text("earlier run\n")
    done = _gpu_check("run", str(tmp_path), env={"WORK_DIR": str(tmp_path / "work")})
    assert done.returncode == 2 and "already holds a summary" in done.stderr
    assert (tmp_path / "summary.txt").read_text() == "earlier run\n"
    assert not (tmp_path / "work").exists()


def test_gpu_check_rejects_an_unknown_part(tmp_path):
    done = _gpu_check("run", str(tmp_path / "results"), env={"ONLY": "everything"})
    assert done.returncode == 2 and "ONLY must be bench or runs" in done.stderr


@pytest.mark.parametrize(
    "log, reason",
    [
        (
            "[rank0]: Traceback (most recent call last):\n"
            "[rank0]: ValueError: When using DeepSpeed, pass a dataloader\n"
            "torch.distributed.elastic.multiprocessing.errors.ChildFailedError:\n"
            "recipes/train_vla.py FAILED\n",
            "ValueError: When using DeepSpeed, pass a dataloader",
        ),
        (
            "train_vla: error: no usable CUDA GPU\n"
            "RuntimeError: train_vla: error: no usable CUDA GPU\n"
            "subprocess.CalledProcessError: Command '[...]' returned non-zero exit status 2.\n",
            "train_vla: error: no usable CUDA GPU",
        ),
    ],
)
def test_gpu_check_reports_what_stopped_a_run(tmp_path, log, reason):
    path = tmp_path / "run.log"
    path.write_text(log)
    script = f'source <(sed -n "/^why()/,/^}}/p" {GPU_CHECK}); why {path}'
    done = subprocess.run(["bash", "-c", script], capture_output=True, text=True, timeout=30)
    assert done.stdout.strip() == reason
