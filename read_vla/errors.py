"""Errors shared by every package (a leaf: imports nothing).

Every error the project raises for a user to fix derives from ``ReadVLAError``, so one
``except ReadVLAError`` catches a bad preset, a bad model setting and a bad command line
alike. Errors of one format keep their own class beside the built-in they refine
(``TrajectoryFileError``, ``SubmissionError``: ``ValueError``).
"""

from __future__ import annotations


class ReadVLAError(Exception):
    """An error a user can fix: its message names the file, field or flag and what is allowed."""


class ConfigError(ReadVLAError, ValueError):
    """A configuration value a user can fix; the message names the field or key and what is allowed.

    Raised by ``ReadVLAConfig`` (model settings) and by the training configuration (presets,
    ``--set`` overrides) alike, so one ``except ConfigError`` catches both.
    """


class CLIError(ReadVLAError):
    """A command-line error: ``read-vla`` prints it as one line and exits with status 2."""
