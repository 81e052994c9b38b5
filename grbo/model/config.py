"""Model configuration: one frozen dataclass with the SMART-nano / mini / tiny presets.

Sizes follow the CAT-K configs (reference section 3.4). Radii are metres; ``time_span`` is in
10 Hz steps (30 = 3 s = 6 token slots), as in CAT-K. Neighbour caps bound the sparse
neighbourhoods each query gathers (``attention.radius_neighbors``): the nearest ``max_*``
keys inside the radius are kept.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from grbo.constants import AUTO_TABLE, STEPS_PER_TOKEN, is_edge_table_size
from grbo.errors import ConfigError

__all__ = ["AUTO_TABLE", "MEMORY_OPTIONS", "PRESETS", "ModelConfig"]

# fields that change only what training keeps for backward (same values and gradients up to rounding)
MEMORY_OPTIONS = ("recompute_edges", "recompute_attention")


@dataclass(frozen=True)
class ModelConfig:
    """Hyper-parameters of ``SmartPolicy``. Build with ``ModelConfig.preset(name, **overrides)``."""

    vocab_size: int = 2048  # K tokens per agent type; must equal the vocabulary's size
    hidden_dim: int = 64
    num_heads: int = 4
    head_dim: int = 8
    num_map_layers: int = 2
    num_agent_layers: int = 4
    num_freq_bands: int = 64  # learnable Fourier frequencies per input component
    pl2pl_radius: float = 10.0  # map-map attention radius, metres
    pl2a_radius: float = 20.0  # map-to-agent attention radius, metres
    a2a_radius: float = 20.0  # agent-agent attention radius, metres
    time_span: int = 20  # temporal attention reach in 10 Hz steps (20 -> 4 token slots back)
    pl2pl_max_neighbors: int = 100  # map tokens per map token (CAT-K: 100)
    pl2a_max_neighbors: int = 64  # map tokens per agent (CAT-K: uncapped; see docs)
    a2a_max_neighbors: int = 32  # agents per agent (CAT-K: 300)
    dropout: float = 0.1
    hist_drop_prob: float = 0.1  # training only: drop an (agent, slot) from the temporal graph
    use_goal: bool = False  # add an embedding of the agent's goal before the output head
    map_shape_points: int = 11  # points per map segment shape (MapTokens.shape [.., 11, 2])
    # How the relative Fourier embeddings of edges (map-map, map-agent, agent-agent; with AUTO_TABLE
    # also temporal) are evaluated. AUTO_TABLE (-1, default): each component's MLP (a function of one
    # scalar) is tabulated per pass and read by linear interpolation from the smallest table whose
    # measured error is within ``embed.TABLE_TOLERANCE`` (the same function to ~1e-4 of its scale;
    # gradients flow through the table; exact evaluation where no table is that accurate, and for
    # edges outside a table's range). 0: exact per-edge evaluation. N > 0: N-point tables for the
    # radius-bounded embeddings, unchecked (an approximation).
    edge_table_size: int = AUTO_TABLE
    # Training memory option, on by default: recompute the relative edge embeddings' MLPs in backward
    # instead of storing their intermediates (``grbo.model.recompute``); exact, no effect without grad.
    recompute_edges: bool = True
    # Training memory option, off by default: rebuild each attention layer's per-edge intermediates
    # (gathered keys and values, scores, attention weights) in backward instead of storing them
    # (``GatedAttention.forward_gathered``); exact, costs a second pass over the edges. For the larger
    # models on small machines: tiny on 4-scene real batches 7.9 -> 4.2 GB peak at 0.79x the scenes/s.
    recompute_attention: bool = False

    def __post_init__(self) -> None:
        checks = {
            "vocab_size": self.vocab_size >= 1, "hidden_dim": self.hidden_dim >= 1,
            "num_heads": self.num_heads >= 1, "head_dim": self.head_dim >= 1,
            "num_map_layers": self.num_map_layers >= 0, "num_agent_layers": self.num_agent_layers >= 1,
            "num_freq_bands": self.num_freq_bands >= 1,
            "pl2pl_radius": self.pl2pl_radius > 0, "pl2a_radius": self.pl2a_radius > 0,
            "a2a_radius": self.a2a_radius > 0, "time_span": self.time_span >= STEPS_PER_TOKEN,
            "pl2pl_max_neighbors": self.pl2pl_max_neighbors >= 1,
            "pl2a_max_neighbors": self.pl2a_max_neighbors >= 1,
            "a2a_max_neighbors": self.a2a_max_neighbors >= 1,
            "dropout": 0.0 <= self.dropout < 1.0, "hist_drop_prob": 0.0 <= self.hist_drop_prob < 1.0,
            "map_shape_points": self.map_shape_points >= 2,
            "edge_table_size": is_edge_table_size(self.edge_table_size),
        }
        for name, ok in checks.items():
            if not ok:
                raise ConfigError(f"ModelConfig.{name}={getattr(self, name)!r} is out of range")

    @property
    def inner_dim(self) -> int:
        """Attention width heads x head_dim."""
        return self.num_heads * self.head_dim

    @property
    def span_slots(self) -> int:
        """Maximum temporal gap in token slots (time_span / 5)."""
        return self.time_span // STEPS_PER_TOKEN

    @staticmethod
    def preset(name: str, **overrides: Any) -> ModelConfig:
        """``nano`` (~1.16 M parameters), ``mini`` (~3.4 M) or ``tiny`` (~7.0 M), plus overrides."""
        if name not in PRESETS:
            raise ConfigError(f"model preset {name!r} unknown; choose one of {sorted(PRESETS)}")
        return dataclasses.replace(PRESETS[name], **overrides)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @staticmethod
    def from_dict(d: dict[str, Any]) -> ModelConfig:
        """Inverse of ``to_dict``; unknown keys raise ConfigError naming them."""
        known = {f.name for f in dataclasses.fields(ModelConfig)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ConfigError(f"ModelConfig: unknown keys {unknown}; known keys are {sorted(known)}")
        return ModelConfig(**d)


PRESETS: dict[str, ModelConfig] = {
    "nano": ModelConfig(),
    "mini": ModelConfig(hidden_dim=128, num_heads=4, head_dim=8, num_map_layers=2, num_agent_layers=4,
                        pl2a_radius=30.0, a2a_radius=60.0, time_span=30),
    "tiny": ModelConfig(hidden_dim=128, num_heads=8, head_dim=16, num_map_layers=3, num_agent_layers=6,
                        pl2a_radius=30.0, a2a_radius=60.0, time_span=30),
}
