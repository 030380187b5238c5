"""Reading OpenScene / NAVSIM log pickles without running code from them.

A NAVSIM log (``navsim_logs/<split>/<log>.pkl``) is a pickled list of frame dicts holding
builtins and numpy arrays (OpenScene's ``create_openscene_metadata.py`` writes it). A plain
``pickle.load`` would run whatever callable the file names, so logs are read with
:class:`LogUnpickler`, which resolves only numpy's array reconstruction helpers, numpy
dtypes and scalar types, and builtin containers. Every other global fails with
:class:`NavsimDataError`.

numpy 2 moved ``numpy.core`` to ``numpy._core``; pickles written under either name load
under either numpy (the names are resolved against the installed one).
"""

from __future__ import annotations

import builtins
import codecs
import importlib
import pickle
from pathlib import Path

import numpy as np


class NavsimDataError(ValueError):
    """Bad NAVSIM / OpenScene input: the file it is about and what is wrong, on one line."""

    def __init__(self, file, reason: str, *, token: str | None = None, kind: str = "log"):
        self.file = str(file)
        self.reason = reason
        self.token = token  # the scene token when one scene is bad, else None (the whole log)
        self.kind = kind  # what is bad: "log", "map", "camera", "frame", ...
        super().__init__(str(self))

    def __str__(self) -> str:
        where = self.file if self.token is None else f"{self.file} (scene {self.token})"
        return f"{where}: {self.reason}"

    def to_dict(self) -> dict:
        return {"file": self.file, "token": self.token, "kind": self.kind, "reason": self.reason}


# numpy's array pickling helpers, by their name inside numpy.core / numpy._core.
_NUMPY_CORE_NAMES = {
    ("multiarray", "_reconstruct"),
    ("multiarray", "scalar"),
    ("numeric", "_frombuffer"),
}
_NUMPY_NAMES = {"ndarray", "dtype"}
# Builtin data types a log may hold (no functions: ``eval``, ``getattr`` etc. stay out).
_BUILTIN_NAMES = {
    "list",
    "dict",
    "tuple",
    "set",
    "frozenset",
    "int",
    "float",
    "complex",
    "str",
    "bytes",
    "bytearray",
    "bool",
    "slice",
    "range",
}


def _numpy_core(submodule: str):
    """``numpy._core.<submodule>`` on numpy 2, ``numpy.core.<submodule>`` on numpy 1."""
    for package in ("numpy._core", "numpy.core"):
        try:
            return importlib.import_module(f"{package}.{submodule}")
        except ImportError:
            continue
    raise ImportError(f"numpy has no core module {submodule!r}")


def _is_scalar_type(value) -> bool:
    return isinstance(value, type) and issubclass(value, np.generic)


class LogUnpickler(pickle.Unpickler):
    """An unpickler that admits numpy arrays, dtypes, numpy scalars and builtin data types only."""

    def find_class(self, module: str, name: str):
        if module in (
            "numpy.core.multiarray",
            "numpy._core.multiarray",
            "numpy.core.numeric",
            "numpy._core.numeric",
        ):
            submodule = module.rsplit(".", 1)[1]
            if (submodule, name) in _NUMPY_CORE_NAMES:
                return getattr(_numpy_core(submodule), name)
        elif module == "numpy" and name in _NUMPY_NAMES:
            return getattr(np, name)
        elif module == "numpy" and _is_scalar_type(getattr(np, name, None)):
            return getattr(np, name)  # numpy scalar types (np.float64, np.int64, np.str_, ...)
        elif module == "numpy.dtypes" and name.endswith("DType"):
            return getattr(importlib.import_module("numpy.dtypes"), name)
        elif module == "builtins" and name in _BUILTIN_NAMES:
            return getattr(builtins, name)
        elif (module, name) == ("_codecs", "encode"):
            return codecs.encode  # how protocol <= 2 stores bytes (numpy buffers): a str -> bytes transform
        raise _RefusedGlobal(
            f"the pickle asks for {module}.{name}, which a NAVSIM log never holds; refusing to load it "
            "(only numpy arrays, dtypes, scalars and builtin data types are admitted)"
        )


class _RefusedGlobal(pickle.UnpicklingError):
    """A pickle naming a global outside the admitted set."""


_TRUNCATED = "log pickle is truncated (ended early); download or copy the log again"


def load_log(path) -> list[dict]:
    """Read one NAVSIM log pickle: a list of frame dicts.

    Args:
        path: ``navsim_logs/<split>/<log>.pkl``.

    Returns:
        The frames in log order.

    Raises:
        NavsimDataError: when the file is missing, truncated, not a pickle, names a global
            outside the admitted set, or is not a list of frame dicts.
    """
    path = Path(path)
    if not path.is_file():
        raise NavsimDataError(path, "log pickle does not exist; check --data-root and --split")
    try:
        with path.open("rb") as handle:
            frames = LogUnpickler(handle).load()
    except _RefusedGlobal as error:
        raise NavsimDataError(path, f"{error}; this is not a NAVSIM log") from None
    except EOFError:
        raise NavsimDataError(path, _TRUNCATED) from None
    except (pickle.UnpicklingError, ValueError, TypeError, AttributeError, IndexError, KeyError) as error:
        if "truncated" in str(error):
            raise NavsimDataError(path, _TRUNCATED) from None
        raise NavsimDataError(
            path, f"log pickle cannot be read ({error}); download or copy the log again"
        ) from None
    if not isinstance(frames, list) or not all(isinstance(frame, dict) for frame in frames):
        raise NavsimDataError(path, f"expected a list of frame dicts, got {type(frames).__name__}")
    return frames
