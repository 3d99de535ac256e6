"""Ctrl-C and SIGTERM held back until a block of the command is done, then raised.

A signal that lands inside a big library's import can be lost or mangled: torch's import swallows the exception
its Python handler raises, and the run goes on as if nothing had been pressed; scipy.fft's turns it into an
ImportError (docs/findings.md, "Ctrl-C inside an import"). Other steps must not be cut in two: an output folder
moved half into place, a thread started but not yet known to its pool. Such blocks run with the signals'
handlers replaced by a note that they came, and the signals are raised again once the block is done (their
handlers run in the main thread, whichever thread the system delivers them to).
"""

import importlib
import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from types import ModuleType

_HELD = (signal.SIGINT, signal.SIGTERM)


@contextmanager
def signals_held() -> Iterator[None]:
    """Hold SIGINT and SIGTERM back while the block runs and raise them once it is done (in the main thread;
    elsewhere, where Python runs no signal handler, nothing is held)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught = []
    previous = {signum: signal.signal(signum, lambda signum, frame: caught.append(signum)) for signum in _HELD}
    try:
        yield
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, signal.SIG_DFL if handler is None else handler)
    for signum in dict.fromkeys(caught):
        signal.raise_signal(signum)


def imported_holding_signals(name: str) -> ModuleType:
    """Import the module ``name`` with SIGINT and SIGTERM held back (signals_held)."""
    with signals_held():
        return importlib.import_module(name)
