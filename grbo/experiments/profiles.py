"""Named pipeline profiles: ``demo`` (about 15 minutes on 2 CPU cores) and ``small`` (the paper's
open-loop tables at small scale, with a beta sweep and three GRBO seeds: about 2 hours on 2 cores
with ``--jobs 2``)."""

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
        # 8 of the 32 scenes, 2 per iteration, 3 passes x 3 PPO epochs = 36 optimiser steps at the
        # small profile's RL learning rate (see its comment): enough to see GRBO move in minutes
        posttrain_overrides={"grbo": ("data.subset=0.25", "epochs=3", "effective_batch=2", "lr=2e-3")},
        methods=("grbo",), rollouts=32, safety_fraction=0.25),
    "small": Profile(
        name="small", train_scenes=100, val_scenes=20,
        pretrain_overrides=("trainer.max_steps=200",),
        # Post-training scaled down for 2 CPU cores (the paper's objective and G, beta, eps kept).
        # The 10% subset is 10 scenes; 2 scenes per iteration x 3 PPO epochs x 10 passes (the paper's
        # epochs=10; 8 until the third session) = 150 optimiser steps per method (the first committed
        # 2 passes of 4 scenes at lr 3e-4, ~18 steps,
        # moved the collision rate by -2.5%). lr 2e-3 for the RL methods: Adam's step size sets
        # how far ~150 steps get; probes (docs/reproduce.md) gave -11% (lr 1e-3) and -23% (lr 2e-3)
        # validation collisions after 30 steps, realism up in both. CAT-K gets the same scenes,
        # iterations and optimiser steps at its own supervised lr (3e-4, pipeline_catk.yaml).
        posttrain_overrides={"grbo": ("epochs=10", "effective_batch=2", "lr=2e-3"),
                             "reinforce": ("epochs=10", "effective_batch=2", "lr=2e-3"),
                             "catk": ("epochs=10", "effective_batch=2")},
        methods=("catk", "reinforce", "grbo", "catk+grbo"), rollouts=32, safety_fraction=0.1, gif_scenes=2,
        real_methods=("imitation", "grbo"),
        # the paper's beta trade-off: GRBO at smaller and larger KL weights than the default 0.1
        beta_sweep=(0.01, 0.03, 0.3),
        # two more training seeds of the GRBO row (same imitation model, subset and evaluation)
        grbo_seeds=(1, 2)),
}


def get_profile(name: str) -> Profile:
    if name not in PROFILES:
        raise GrboError(f"profile {name!r} unknown; choose one of {', '.join(PROFILES)} (or closed-loop)")
    return PROFILES[name]
