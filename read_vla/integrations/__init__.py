"""Bridges to other tools. Each submodule imports its tool lazily, so none is needed to import this.

- ``read_vla.integrations.navsim``: ``ReadVLAAgent`` for NAVSIM's own evaluator, and NAVSIM's
  submission file (``write_submission``, ``read_submission``, safe to read: nothing in the
  file is executed).
"""
