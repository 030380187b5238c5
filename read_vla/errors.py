"""Errors shared by every package (a leaf: imports nothing)."""

from __future__ import annotations


class ConfigError(ValueError):
    """A configuration value a user can fix; the message names the field or key and what is allowed.

    Raised by ``ReadVLAConfig`` (model settings) and by the training configuration (presets,
    ``--set`` overrides) alike, so one ``except ConfigError`` catches both.
    """
