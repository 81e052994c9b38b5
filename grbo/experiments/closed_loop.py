"""``grbo reproduce --profile closed-loop``: pre-train a goal-conditioned nano on synthetic scenes,
then compare Top-K with hybrid Warm-K/Top-K receding-horizon planning (method.md, section 5) on
unprotected straight and right-turn scenes. Resumable per stage, like the open-loop pipeline."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from grbo.experiments.pipeline import Pipeline, Profile, _config_path

# 400 steps of 4 scenes (~25 passes over the 64 scenes; ~1 h on one shared CPU core at ~8 s a
# step); the yaml's 1500 are for a machine with more cores
CLOSED_LOOP = Profile(name="closed-loop", train_scenes=64, val_scenes=0,
                      pretrain_overrides=("trainer.max_steps=400",), methods=())


def reproduce_closed_loop(out: Path, *, real_data: str | None = None, device: str = "cpu",
                          synthetic_per_type: int = 4, synthetic_seed: int = 100, study_cfg: Any = None,
                          profile: Profile = CLOSED_LOOP, others: str = "policy") -> dict[str, Any]:
    """Run (or resume) the closed-loop study into ``out``; returns the stage record. Defaults:
    3 seeds, agents cropped to 30 m around the ego (CPU time), the paper's Top-K vs hybrid;
    ``others``: "policy" (reactive sim agents) or "log" (log replay), when ``study_cfg`` is None."""
    from grbo.plan.study import StudyConfig

    cfg = study_cfg if study_cfg is not None else StudyConfig(seeds=(0, 1, 2), crop_radius=30.0, others=others)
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

    def study(checkpoint: str) -> dict[str, Any]:
        from grbo.plan.study import run_closed_loop_study

        summary = run_closed_loop_study(checkpoint, data=real_data, synthetic=synthetic_per_type,
                                        synthetic_seed=synthetic_seed, out_dir=out, device=device, cfg=cfg)
        return {"summary": str(out / "summary.json"), "rows": len(summary.get("rows", []))}

    ckpt = pipe.stage("pretrain_goal", pretrain)["checkpoint"]
    return pipe.stage("closed_loop_study", lambda: study(ckpt))
