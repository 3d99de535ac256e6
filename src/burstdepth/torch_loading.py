"""torch, imported with Ctrl-C and SIGTERM held back until it is loaded (held_signals).

The command imports torch only where the network runs, in the middle of a run, where a signal landing inside
torch's own import would be swallowed (docs/findings.md).

    from ..torch_loading import torch
"""

from .held_signals import imported_holding_signals

torch = imported_holding_signals("torch")
