"""Reading pickles without running code from them: one unpickler, one table of admitted names.

A plain ``pickle.load`` calls whatever global the file names. ``RestrictedUnpickler``
resolves only the names of plain data: numpy's array and scalar reconstruction helpers,
numpy dtypes and scalar types, builtin data types (no functions: ``eval``, ``getattr``
and the like stay out) and the ``_codecs.encode`` with which protocol <= 2 stores bytes;
a caller adds the few classes of its own format (``extra``). Every other global raises
``RefusedGlobal`` before anything is built from it. Arrays of Python objects are refused
unless asked for (their elements go through the same table either way).

numpy 2 moved ``numpy.core`` to ``numpy._core``; pickles written under either name load
under either numpy (the names are resolved against the installed one).

This module imports nothing of the project, so any package may use it.
"""

from __future__ import annotations

import builtins
import codecs
import importlib
import io
import pickle
from collections.abc import Mapping

import numpy as np

# numpy's array pickling helpers, by their name inside numpy.core / numpy._core.
NUMPY_CORE_NAMES = frozenset(
    {("multiarray", "_reconstruct"), ("multiarray", "scalar"), ("numeric", "_frombuffer")}
)
NUMPY_CORE_MODULES = ("numpy.core", "numpy._core")
BUILTIN_NAMES = frozenset(
    {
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
    }
    | {"slice", "range"}
)


class RefusedGlobal(pickle.UnpicklingError):
    """The pickle names a global outside the admitted table (``module.name`` in ``.name``)."""

    def __init__(self, module: str, name: str, reason: str = "it is not plain data"):
        self.name = f"{module}.{name}"
        super().__init__(f"the pickle asks for {self.name}; {reason}")


def numpy_core(submodule: str):
    """``numpy._core.<submodule>`` on numpy 2, ``numpy.core.<submodule>`` on numpy 1."""
    for package in ("numpy._core", "numpy.core"):
        try:
            return importlib.import_module(f"{package}.{submodule}")
        except ImportError:
            continue
    raise ImportError(f"numpy has no core module {submodule!r}")


class RestrictedUnpickler(pickle.Unpickler):
    """An unpickler that admits plain data only, plus the classes a format names in ``extra``.

    Args:
        file: a binary file object.
        extra: ``(module, name) -> object`` for the format's own classes (e.g. a record type
            standing in for a class the writer used).
        object_arrays: admit numpy arrays of dtype ``object`` (their elements are still
            resolved through this table).
    """

    def __init__(self, file, *, extra: Mapping[tuple[str, str], object] | None = None, object_arrays=False):
        super().__init__(file)
        self._extra = dict(extra or {})
        self._object_arrays = object_arrays

    def _dtype(self, *args):
        dtype = np.dtype(*args)
        if dtype.hasobject and not self._object_arrays:
            raise pickle.UnpicklingError("numpy arrays of Python objects are not accepted")
        return dtype

    def find_class(self, module: str, name: str):
        if (module, name) in self._extra:
            return self._extra[(module, name)]
        package, _, submodule = module.rpartition(".")
        if package in NUMPY_CORE_MODULES and (submodule, name) in NUMPY_CORE_NAMES:
            return getattr(numpy_core(submodule), name)
        if module == "numpy":
            if name == "dtype":
                return self._dtype
            if name == "ndarray":
                return np.ndarray
            value = getattr(np, name, None)
            if isinstance(value, type) and issubclass(value, np.generic):
                return value  # numpy scalar types (np.float64, np.int64, np.str_, ...)
        if module == "numpy.dtypes" and name.endswith("DType"):
            dtype_class = getattr(importlib.import_module("numpy.dtypes"), name, None)
            if dtype_class is not None and (self._object_arrays or name != "ObjectDType"):
                return dtype_class
        if module == "builtins" and name in BUILTIN_NAMES:
            return getattr(builtins, name)
        if (module, name) == ("_codecs", "encode"):
            return codecs.encode  # how protocol <= 2 stores bytes (numpy buffers): a str -> bytes transform
        raise RefusedGlobal(module, name)


def restricted_loads(data: bytes, **kwargs):
    """``pickle.loads`` through ``RestrictedUnpickler`` (keyword arguments as its own)."""
    return RestrictedUnpickler(io.BytesIO(data), **kwargs).load()
