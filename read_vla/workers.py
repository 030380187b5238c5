"""Worker process pools that never run the user's script again, and leave Ctrl-C to it.

Python starts ``spawn`` and ``forkserver`` workers by importing the main module again (as
``__mp_main__``), so a script that calls a parallel builder without an ``if __name__ ==
"__main__":`` guard builds again in every worker, which start workers of their own: it never
finishes. Our workers run only functions of this package, so ``start_pool`` hides the main
module from them while they start. Each worker also ignores SIGINT: Ctrl-C interrupts the
main process alone, which then stops the pool, instead of every worker printing a traceback.

A leaf module: it imports nothing of the project.
"""

from __future__ import annotations

import signal
import sys
from contextlib import contextmanager


def _start_worker(initializer, initargs) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if initializer is not None:
        initializer(*initargs)


@contextmanager
def _main_module_hidden():
    """While workers start: a main module with neither file nor spec, which they do not import."""
    main = sys.modules.get("__main__")
    if main is None:
        yield
        return
    saved = {name: main.__dict__[name] for name in ("__file__", "__spec__") if name in main.__dict__}
    main.__dict__.pop("__file__", None)
    main.__spec__ = None
    try:
        yield
    finally:
        main.__dict__.pop("__spec__", None)
        main.__dict__.update(saved)


def start_pool(context, num_proc: int, initializer=None, initargs: tuple = ()):
    """``context.Pool(num_proc, ...)`` whose workers skip the main module and ignore SIGINT.

    Args:
        context: a ``multiprocessing`` context (``spawn`` or ``forkserver``; ``fork`` copies the
            parent and imports nothing, so hiding changes nothing there).
        initializer, initargs: as for ``multiprocessing.Pool``, run after the signal set-up.
    """
    with _main_module_hidden():
        return context.Pool(num_proc, initializer=_start_worker, initargs=(initializer, initargs))
