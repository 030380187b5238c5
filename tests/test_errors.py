"""One base for the errors a user can fix: presets, model settings and the command line."""

from __future__ import annotations

import pytest

from read_vla.cli import main
from read_vla.errors import CLIError, ConfigError, ReadVLAError
from read_vla.model import ReadVLAConfig
from read_vla.training import load_config


def test_user_errors_share_one_base():
    assert issubclass(ConfigError, ReadVLAError) and issubclass(ConfigError, ValueError)
    assert issubclass(CLIError, ReadVLAError) and not issubclass(CLIError, ValueError)
    with pytest.raises(ReadVLAError, match=r"train.field_compile"):
        load_config(overrides=["train.field_compile=3"])
    with pytest.raises(ReadVLAError):
        ReadVLAConfig(num_queries=0)


def test_the_command_line_prints_its_errors_as_one_line(tmp_path, capsys, monkeypatch):
    import read_vla.cli as cli

    out = tmp_path / "field.png"
    out.write_bytes(b"")
    cases = {
        str(out): f"--out {out} exists; pass --overwrite to replace it",
        str(tmp_path / "field.jpg"): f"--out {tmp_path / 'field.jpg'}: use a .png, .pdf, .svg file name",
        str(tmp_path / "missing" / "x.png"): (
            f"--out {tmp_path / 'missing' / 'x.png'}: the folder {tmp_path / 'missing'} does not exist; create it first"
        ),
    }
    for given, message in cases.items():
        assert main(["field-demo", "--out", given]) == 2
        assert capsys.readouterr().err == f"read-vla field-demo: error: {message}\n"
    assert not (tmp_path / "missing").exists()  # nothing is created on the way

    def interrupted(args):
        raise KeyboardInterrupt

    def denied(args):
        raise PermissionError(13, "Permission denied", "/root/out.png")

    for run, code, message in (
        (interrupted, 130, "interrupted; nothing was written"),
        (denied, 2, "error: cannot write /root/out.png: permission denied"),
    ):
        monkeypatch.setattr(cli.field_demo, "run", run)
        assert main(["field-demo", "--out", str(tmp_path / "y.png")]) == code
        assert capsys.readouterr().err == f"read-vla field-demo: {message}\n"
