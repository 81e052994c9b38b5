"""``grbo reproduce --profile closed-loop``: pre-train a goal-conditioned nano on synthetic scenes,
optionally post-train it (GRBO or CAT-K on the same scenes, goals from the log), then compare Top-K
with hybrid Warm-K/Top-K receding-horizon planning (method.md, section 5) on unprotected straight
and right-turn scenes. Resumable per stage, like the open-loop pipeline."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from grbo.errors import ConfigError
from grbo.experiments.pipeline import Pipeline, Profile, _config_path
from grbo.experiments.profiles import PROFILES

# 400 steps of 4 scenes (~25 passes over the 64 scenes; ~1 h on one shared CPU core at ~8 s a
# step); the yaml's 1500 are for a machine with more cores. Post-training the goal model
# (``goal_posttrain``): the small open-loop profile's settings (10 passes, 2 scenes per iteration,
# RL lr 2e-3) on a 15% subset of the 64 pre-training scenes (~10 scenes, as the small profile's 10%
# of 100), at the paper's beta 0.1. (Beta 0.03, the best of the small profile's open-loop sweep,
# taught this goal model to stand still: docs/planning.md.)
CLOSED_LOOP = Profile(name="closed-loop", train_scenes=64, val_scenes=0,
                      pretrain_overrides=("trainer.max_steps=400",), methods=(),
                      posttrain_overrides={
                          "grbo": (*PROFILES["small"].posttrain_overrides["grbo"], "data.subset=0.15", "beta=0.1"),
                          "catk": (*PROFILES["small"].posttrain_overrides["catk"], "data.subset=0.15")})


def reproduce_closed_loop(out: Path, *, real_data: str | None = None, device: str = "cpu",
                          synthetic_per_type: int = 4, synthetic_seed: int = 100, study_cfg: Any = None,
                          profile: Profile = CLOSED_LOOP, others: str = "policy",
                          goal_posttrain: str | None = None,
                          posttrain_overrides: tuple[str, ...] = ()) -> dict[str, Any]:
    """Run (or resume) the closed-loop study into ``out``; returns the stage record. Defaults:
    3 seeds, agents cropped to 30 m around the ego and 1024-point edge lookup tables (CPU time;
    ~1.5x faster rollouts, token probabilities within ~3e-5), the paper's Top-K vs hybrid;
    ``others``: "policy" (reactive sim agents) or "log" (log replay), when ``study_cfg`` is None.
    ``goal_posttrain`` ("grbo" | "catk"): post-train the goal model first and plan with that one.
    Studies other than the default (imitation model, reactive others) go to ``out/study_<tag>``
    (tags ``grbo``, ``log``, ``grbo_log``, ...); the record's "out" names the folder."""
    from grbo.plan.study import StudyConfig

    if goal_posttrain not in (None, *profile.posttrain_overrides):
        raise ConfigError(f"goal_posttrain={goal_posttrain!r}: choose one of {', '.join(profile.posttrain_overrides)}")

    cfg = study_cfg if study_cfg is not None else StudyConfig(seeds=(0, 1, 2), crop_radius=30.0, others=others,
                                                              edge_table_size=1024)
    pipe = Pipeline(profile, out, device=device)

    def pretrain() -> dict[str, Any]:
        from grbo.train.config import PretrainConfig, load_config
        from grbo.train.loop import run_pretrain

        run = out / "runs" / "goal"
        cfg = load_config(PretrainConfig, _config_path("configs/experiment/pretrain_goal_synth.yaml"),
                          [f"trainer.out_dir={run}", f"data.synthetic.num_scenes={profile.train_scenes}",
                           *profile.pretrain_overrides])
        res = run_pretrain(cfg, resume=(run / "checkpoints" / "last.ckpt").exists())
        return {"checkpoint": str(res.policy_path), "steps": res.global_step}

    # the default study (imitation goal model, reactive others) writes into ``out``; the others
    # into ``out/study_<tag>``, so that they share the pre-trained model without overwriting it
    tag = "_".join(x for x in (goal_posttrain, "log" if cfg.others == "log" else None) if x)
    study_out = out / f"study_{tag}" if tag else out

    def study(checkpoint: str) -> dict[str, Any]:
        from grbo.plan.study import run_closed_loop_study

        summary = run_closed_loop_study(checkpoint, data=real_data, synthetic=synthetic_per_type,
                                        synthetic_seed=synthetic_seed, out_dir=study_out, device=device, cfg=cfg)
        return {"summary": str(study_out / "summary.json"), "out": str(study_out),
                "rows": len(summary.get("rows", []))}

    ckpt = pipe.stage("pretrain_goal", pretrain)["checkpoint"]
    if goal_posttrain is not None:
        init = ckpt
        scenes = {"synthetic": {"num_scenes": profile.train_scenes, "seed": 0}}  # the pre-training scenes
        ckpt = pipe.stage(f"posttrain_goal_{goal_posttrain}", lambda: pipe.posttrain(
            goal_posttrain, init, scenes, extra=posttrain_overrides, run=f"goal_{goal_posttrain}"))["checkpoint"]
    return pipe.stage("closed_loop_study" + (f"_{tag}" if tag else ""), lambda: study(ckpt))
