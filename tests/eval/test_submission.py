"""NAVSIM's submission file without NAVSIM: its layout, the safe reader, round trips."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

from read_vla.eval import submission as submission_module
from read_vla.eval.submission import SubmissionError, read_submission, write_submission
from read_vla.integrations import navsim


def _poses(offset: float = 0.0) -> np.ndarray:
    t = 0.5 * np.arange(1, 9)
    return np.stack([5.0 * t + offset, 0.1 * t, np.zeros(8)], axis=-1)


def test_written_submission_loads_in_navsim_as_its_own_classes(tmp_path, fake_navsim):
    path = write_submission(
        tmp_path / "submission.pkl", {"tok-a": _poses(), "tok-b": _poses(1.0)}, team_name="us", email="a@b.c"
    )
    # NAVSIM's evaluator does a plain pickle.load: the file must name its classes.
    data = pickle.loads(path.read_bytes())
    assert set(data) == {"team_name", "authors", "email", "institution", "country / region", "predictions"}
    assert data["team_name"] == "us" and data["email"] == "a@b.c"
    assert len(data["predictions"]) == 1
    trajectory = data["predictions"][0]["tok-b"]
    assert isinstance(trajectory, fake_navsim.Trajectory)
    assert trajectory.poses.dtype == np.float32 and trajectory.poses.shape == (8, 3)
    np.testing.assert_allclose(trajectory.poses, _poses(1.0), rtol=1e-6)
    sampling = trajectory.trajectory_sampling
    assert isinstance(sampling, fake_navsim.TrajectorySampling)
    assert (sampling.num_poses, sampling.time_horizon, sampling.interval_length) == (8, 4.0, 0.5)


def test_two_stage_layout_and_round_trip(tmp_path):
    path = write_submission(tmp_path / "s.pkl", {"t": _poses()}, two_stage=True)
    submission = read_submission(path)
    assert set(submission.predictions) == {"first_stage_predictions", "second_stage_predictions"}
    np.testing.assert_allclose(submission.trajectories()["t"], _poses(), rtol=1e-6)
    moved = submission.replaced({"t": _poses(3.0)})
    again = read_submission(write_submission(tmp_path / "r.pkl", moved))
    assert set(again.predictions) == set(submission.predictions)
    np.testing.assert_allclose(again.trajectories()["t"], _poses(3.0), rtol=1e-6)
    with pytest.raises(FileExistsError, match="exists; pass overwrite=True"):
        write_submission(path, {"t": _poses()})


def test_reads_a_submission_that_navsim_pickled(tmp_path, fake_navsim):
    sampling = fake_navsim.TrajectorySampling(8, 4.0, 0.5)
    data = {
        "team_name": "x",
        "predictions": [{"tok": fake_navsim.Trajectory(_poses().astype(np.float32), sampling)}],
    }
    path = tmp_path / "navsim.pkl"
    path.write_bytes(pickle.dumps(data))
    submission = read_submission(path)
    assert submission.metadata == {"team_name": "x"}
    np.testing.assert_allclose(submission.trajectories()["tok"], _poses(), rtol=1e-6)


class _Payload:
    def __reduce__(self):
        return (print, ("this must never run",))


def test_the_reader_runs_no_code_from_the_file(tmp_path, capsys):
    path = tmp_path / "evil.pkl"
    path.write_bytes(pickle.dumps({"predictions": [{"t": _Payload()}]}))
    with pytest.raises(SubmissionError, match=r"references builtins\.print"):
        read_submission(path)
    assert "must never run" not in capsys.readouterr().out
    objects = tmp_path / "objects.pkl"
    objects.write_bytes(pickle.dumps({"predictions": [{"t": np.array([object()] * 3)}]}))
    with pytest.raises(SubmissionError, match="not a NAVSIM submission"):
        read_submission(objects)


@pytest.mark.parametrize(
    "content, message",
    [
        ([1, 2], "a NAVSIM submission is a dict"),
        ({"team_name": "x"}, "no 'predictions'"),
        ({"predictions": [{"t": np.zeros((6, 3))}]}, r"expected 8 poses .* got shape \(6, 3\)"),
        ({"predictions": [{"t": np.full((8, 3), np.nan)}]}, "NaN or Inf"),
        ({"predictions": "nope"}, "must be a list"),
    ],
)
def test_bad_submissions_name_file_and_entry(tmp_path, content, message):
    path = tmp_path / "bad.pkl"
    path.write_bytes(pickle.dumps(content))
    with pytest.raises(SubmissionError, match=message):
        read_submission(path)
    (tmp_path / "text.pkl").write_text("not a pickle")
    with pytest.raises(SubmissionError, match="text.pkl: not a NAVSIM submission pickle"):
        read_submission(tmp_path / "text.pkl")


def test_the_navsim_bridge_keeps_the_submission_names():
    for name in ("Submission", "SubmissionError", "read_submission", "write_submission", "check_poses"):
        assert getattr(navsim, name) is getattr(submission_module, name)
