"""grbo: post-training and test-time scaling of tokenized traffic sim agents.

Layers (imports point one way): ``geometry, data -> tokens -> model``; ``sim`` knows
nothing of ``model``; ``train``, ``metrics``, ``cli`` sit on top.
"""

# OpenMP's wait policy is left to libgomp's default (threads spin briefly, then sleep): with
# OMP_WAIT_POLICY=PASSIVE (grbo's default until session 15) one 2-thread process ran 1.6x slower
# on a 2-vCPU VM (each parallel region waits for a futex wake-up). Spinning costs a lot only when
# several multi-threaded processes share the cores; grbo's own worker processes run one thread
# each, and CPU DDP ranks split the cores (``grbo.train.loop``). Set OMP_WAIT_POLICY=PASSIVE
# before starting Python when other jobs share the cores.

from grbo.allocator import tune_malloc as _tune_malloc

_tune_malloc()  # large tensors stay in the heap instead of being page-faulted in every step

__version__ = "0.1.0"
