"""Reading OpenScene / NAVSIM log pickles without running code from them.

A NAVSIM log (``navsim_logs/<split>/<log>.pkl``) is a pickled list of frame dicts holding
builtins and numpy arrays (OpenScene's ``create_openscene_metadata.py`` writes it). A plain
``pickle.load`` would run whatever callable the file names, so logs are read with
``read_vla.restricted_pickle.RestrictedUnpickler``, which resolves only numpy's array
reconstruction helpers, numpy dtypes and scalar types, and builtin containers. Every other
global fails with :class:`NavsimDataError`.
"""

from __future__ import annotations

import pickle
from pathlib import Path

from read_vla.restricted_pickle import RefusedGlobal, RestrictedUnpickler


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
            frames = RestrictedUnpickler(handle, object_arrays=True).load()
    except RefusedGlobal as error:
        raise NavsimDataError(
            path,
            f"the pickle asks for {error.name}, which a NAVSIM log never holds; refusing to load it "
            "(only numpy arrays, dtypes, scalars and builtin data types are admitted); "
            "this is not a NAVSIM log",
        ) from None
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
