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


def test_the_command_line_prints_its_errors_as_one_line(tmp_path, capsys):
    out = tmp_path / "field.png"
    out.write_bytes(b"")
    assert main(["field-demo", "--out", str(out)]) == 2
    assert (
        capsys.readouterr().err
        == f"read-vla field-demo: error: {out} exists; pass --overwrite to replace it\n"
    )
