"""Imports in the middle of a run, with Ctrl-C and SIGTERM held back until the module is loaded.

A signal that lands while a big library's import runs can be lost or mangled: torch's import swallows the
exception its Python handler raises, and the run goes on as if nothing had been pressed; scipy.fft's turns it
into an ImportError (docs/findings.md, "Ctrl-C inside an import"). So such imports run with both signals caught
and raise them again once they are done.
"""

import importlib
import signal
import threading
from types import ModuleType

_HELD = (signal.SIGINT, signal.SIGTERM)


def imported_holding_signals(name: str) -> ModuleType:
    """Import the module ``name``; a SIGINT or SIGTERM that arrives meanwhile is raised again after the import
    (in the main thread; elsewhere, where Python delivers no signal, a plain import)."""
    if threading.current_thread() is not threading.main_thread():
        return importlib.import_module(name)
    caught = []
    previous = {signum: signal.signal(signum, lambda signum, frame: caught.append(signum)) for signum in _HELD}
    try:
        module = importlib.import_module(name)
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, signal.SIG_DFL if handler is None else handler)
    for signum in dict.fromkeys(caught):
        signal.raise_signal(signum)
    return module
