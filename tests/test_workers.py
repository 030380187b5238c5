"""Worker pools: a script without a main guard builds once, and Ctrl-C reaches the main process alone."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _run(script: str, tmp_path, **kwargs) -> subprocess.Popen:
    path = tmp_path / "script.py"
    path.write_text(textwrap.dedent(script))
    env = {**os.environ, "PYTHONPATH": REPO, "OMP_NUM_THREADS": "1"}
    return subprocess.Popen(
        [sys.executable, str(path)],
        cwd=tmp_path,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        **kwargs,
    )


def test_a_script_without_a_main_guard_builds_once(tmp_path):
    script = f"""
    from read_vla.data.builders import build_synthetic
    print("building", flush=True)
    build_synthetic({str(tmp_path / "out")!r}, 6, num_proc=2, progress=False)
    print("done", flush=True)
    """
    process = _run(script, tmp_path)
    out, err = process.communicate(timeout=300)  # before the fix the workers rebuilt without end
    assert process.returncode == 0, err
    assert out.split() == ["building", "done"]


def test_ctrl_c_interrupts_the_main_process_and_not_each_worker(tmp_path):
    script = """
    import multiprocessing, signal, time
    from read_vla.workers import start_pool
    if __name__ == "__main__":
        # As in a terminal, whatever this test runs under (a background job starts with SIGINT
        # ignored, and spawned workers would inherit that).
        signal.signal(signal.SIGINT, signal.default_int_handler)
        with start_pool(multiprocessing.get_context("spawn"), 2) as pool:
            print("started", flush=True)
            try:
                pool.map(time.sleep, [30, 30])
            except KeyboardInterrupt:
                time.sleep(2.0)  # time for the workers to report theirs, had they got one
                raise
    """
    process = _run(script, tmp_path, start_new_session=True)
    assert process.stdout.readline().strip() == "started"
    time.sleep(4.0)  # the workers are up and asleep
    os.killpg(process.pid, signal.SIGINT)  # what a terminal's Ctrl-C sends: the whole group
    _, err = process.communicate(timeout=60)
    assert process.returncode != 0
    assert err.count("KeyboardInterrupt") == 1, err  # the main process's, none from the workers
