"""torch, imported with Ctrl-C and SIGTERM held back until it is loaded.

The command imports torch only where the network runs, in the middle of a run. A signal
that lands while torch's own import runs can be lost: the exception its Python handler raises is swallowed
inside that import, and the run goes on as if nothing had been pressed (docs/findings.md). So the import runs
with both signals caught and raises them again once it is done.

    from ..torch_loading import torch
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


torch = imported_holding_signals("torch")
