"""grbo: post-training and test-time scaling of tokenized traffic sim agents.

Layers (imports point one way): ``geometry, data -> tokens -> model``; ``sim`` knows
nothing of ``model``; ``train``, ``metrics``, ``cli`` sit on top.
"""

import os as _os

# OpenMP threads that spin while waiting make multi-threaded CPU runs 5-9x slower whenever the
# cores are shared; passive waiting costs nothing measurable when they are not. Only effective
# when grbo is imported before torch (the CLI does); set OMP_WAIT_POLICY yourself to override.
_os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from grbo.allocator import tune_malloc as _tune_malloc  # noqa: E402

_tune_malloc()  # large tensors stay in the heap instead of being page-faulted in every step

__version__ = "0.1.0"
