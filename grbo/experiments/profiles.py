"""Named pipeline profiles: ``demo`` (about 15 minutes on 2 CPU cores) and ``small`` (the paper's
open-loop tables at small scale, an hour or more on 2 cores)."""

from __future__ import annotations

from grbo.errors import GrboError
from grbo.experiments.pipeline import Profile

PROFILES: dict[str, Profile] = {
    # a minute-long end-to-end check of every stage (tests, CI)
    "smoke": Profile(
        name="smoke", train_scenes=6, val_scenes=3,
        pretrain_overrides=("trainer.max_steps=6", "trainer.progress_bar=false", "model.hidden_dim=16",
                            "model.num_heads=2", "model.head_dim=8", "model.num_map_layers=1",
                            "model.num_agent_layers=1", "model.num_freq_bands=4", "model.pl2a_max_neighbors=8",
                            "model.a2a_max_neighbors=8", "model.pl2pl_max_neighbors=8"),
        posttrain_overrides={"grbo": ("data.subset=0.5", "max_iterations=1", "group_size=2"),
                             "catk": ("data.subset=0.5", "max_iterations=1")},
        methods=("grbo",), rollouts=2, safety_fraction=0.34),
    "demo": Profile(
        name="demo", train_scenes=32, val_scenes=8,
        pretrain_overrides=("trainer.max_steps=150", "data.batch_size=2"),
        posttrain_overrides={"grbo": ("data.subset=0.25", "epochs=2")},
        methods=("grbo",), rollouts=32, safety_fraction=0.25),
    "small": Profile(
        name="small", train_scenes=100, val_scenes=20,
        pretrain_overrides=("trainer.max_steps=200",),
        posttrain_overrides={m: ("epochs=2",) for m in ("grbo", "catk", "reinforce")},
        methods=("catk", "reinforce", "grbo", "catk+grbo"), rollouts=32, safety_fraction=0.1, gif_scenes=2,
        real_methods=("imitation", "grbo")),
}


def get_profile(name: str) -> Profile:
    if name not in PROFILES:
        raise GrboError(f"profile {name!r} unknown; choose one of {', '.join(PROFILES)} (or closed-loop)")
    return PROFILES[name]
