"""grbo: post-training and test-time scaling of tokenized traffic sim agents.

Layers (imports point one way): ``geometry, data -> tokens -> model``; ``sim`` knows
nothing of ``model``; ``train``, ``metrics``, ``cli`` sit on top.
"""

__version__ = "0.1.0"
