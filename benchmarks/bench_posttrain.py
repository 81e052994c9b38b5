"""Benchmark: time of one GRBO iteration split into rollout, reward, reference scoring and
policy forward/backward (+ optimiser step), and its ratio to the pure rollout cost of its G
rollouts (target < 2). All parts are measured side by side in one process on the same scenes.

    .venv/bin/python benchmarks/bench_posttrain.py --out benchmarks/results [--device cuda]

Writes ``bench_posttrain.json`` and ``bench_posttrain.md`` under ``--out`` (the device name is
part of the file name when it is not the CPU, so CPU and GPU figures sit side by side).
"""

from __future__ import annotations

import argparse
import copy
import os
import platform
import statistics
import time
from pathlib import Path

import torch

from grbo.data.scenario import collate
from grbo.fsutil import atomic_write_json, atomic_write_text
from grbo.model.config import ModelConfig
from grbo.model.policy import SmartPolicy, count_parameters
from grbo.sampling.base import bind
from grbo.sim.rollout import RolloutEngine
from grbo.tokens.build import BuildConfig, build_vocab
from grbo.train.grbo import default_freeze
from grbo.train.posttrain import _limit_agents, freeze_modules
from grbo.train.posttrain_config import RewardConfig
from grbo.train.rewards import compute_rewards
from grbo.train.rl_losses import grbo_objective, group_advantages
from grbo.train.rollout_batch import future_inputs, rollout_valid_10hz, score_tokens, shared_context


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _timed(fn, device):
    _sync(device)
    t = time.perf_counter()
    out = fn()
    _sync(device)
    return out, time.perf_counter() - t


def one_iteration(policy, ref, scn, g: int, k: int, seed: int, opt, device, *, share: bool = True,
                  precision: str = "fp32") -> dict[str, float]:
    """One GRBO iteration on ``scn`` (B scenes, one micro-batch), each phase timed. ``share``: the
    rollout records its teacher-forcing context and the reference and the policy re-use it (what
    ``GRBOMethod`` does; with bf16 rollouts the context is computed once in fp32 instead)."""
    engine = RolloutEngine(precision=precision, record_context=share)
    sampler = bind("top_k", k=k, temperature=1.0)
    gen = torch.Generator(device=device).manual_seed(seed)
    policy.eval()
    with torch.no_grad():
        ro, t_roll = _timed(lambda: engine.rollout(policy, scn, sampler, g, gen=gen), device)
        terms, t_rew = _timed(lambda: compute_rewards(ro.traj, rollout_valid_10hz(ro.token_valid), ro.scn,
                                                      RewardConfig(), g), device)
        adv = group_advantages(terms.reward, g)
        r_inputs = future_inputs(ro)
        ctx, t_ctx = _timed(lambda: shared_context(policy, ro.inputs, r_inputs, g, ro) if share else None, device)
        ref_s, t_ref = _timed(lambda: score_tokens(ref, ro.inputs, r_inputs, ro.tokens, g, context=ctx)[0], device)
    mask = ro.token_valid & terms.mask.unsqueeze(-1)

    def fwd_bwd():
        s, _ = score_tokens(policy, ro.inputs, r_inputs, ro.tokens, g, context=ctx)
        loss, _, _ = grbo_objective(s.logp, s.logp.detach(), ref_s.logp, adv, mask)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        return loss

    _, t_fb = _timed(fwd_bwd, device)

    def step():
        torch.nn.utils.clip_grad_norm_([p for p in policy.parameters() if p.requires_grad], 0.5)
        opt.step()

    _, t_opt = _timed(step, device)
    total = t_roll + t_rew + t_ctx + t_ref + t_fb + t_opt
    return {"rollout_s": t_roll, "reward_s": t_rew, "context_s": t_ctx, "ref_score_s": t_ref,
            "forward_backward_s": t_fb,
            "optimizer_s": t_opt, "iteration_s": total, "ratio_iteration_to_rollout": total / t_roll,
            "collision_rate": float(terms.collided.sum() / terms.mask.sum().clamp(min=1))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="benchmarks/results")
    ap.add_argument("--device", default="auto")
    ap.add_argument("--preset", default="nano")
    ap.add_argument("--scenes", type=int, default=4, help="scenes per micro-batch")
    ap.add_argument("--group-size", type=int, default=8)
    ap.add_argument("--max-agents", type=int, default=32)
    ap.add_argument("--vocab-size", type=int, default=512)
    ap.add_argument("--top-k", type=int, default=48)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    device = torch.device("cuda" if args.device == "auto" and torch.cuda.is_available() else
                          ("cpu" if args.device == "auto" else args.device))
    torch.manual_seed(0)
    from grbo.data.synth import generate

    scenes = [_limit_agents(s, args.max_agents) for s in generate(args.scenes, 0)]
    vocab = build_vocab(scenes, BuildConfig(size=args.vocab_size, fill_pool=20000)).to(device)
    policy = SmartPolicy(ModelConfig.preset(args.preset, vocab_size=args.vocab_size), vocab).to(device)
    ref = copy.deepcopy(policy).eval().requires_grad_(False)
    freeze_modules(policy, default_freeze(policy))
    opt = torch.optim.AdamW([p for p in policy.parameters() if p.requires_grad], lr=5e-5)
    scn = collate(scenes).to(device)
    variants = {"shared context, fp32 rollouts": (True, "fp32"), "no sharing, fp32 rollouts": (False, "fp32"),
                "shared context, bf16 rollouts": (True, "bf16")}
    for share, prec in variants.values():  # warm-up
        one_iteration(policy, ref, scn, args.group_size, args.top_k, 0, opt, device, share=share, precision=prec)
    runs: dict[str, list] = {name: [] for name in variants}
    for r in range(args.repeats):  # interleaved, so that load changes hit every variant alike
        for name, (share, prec) in variants.items():
            runs[name].append(one_iteration(policy, ref, scn, args.group_size, args.top_k, r + 1, opt, device,
                                            share=share, precision=prec))
    meds = {name: {k: statistics.median(x[k] for x in rs) for k in rs[0]} for name, rs in runs.items()}
    med = meds["shared context, fp32 rollouts"]
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else f"CPU ({platform.processor() or 'cpu'}, "\
        f"{torch.get_num_threads()} threads)"
    result = {
        "benchmark": "posttrain_grbo_iteration", "device": name, "preset": args.preset,
        "parameters": count_parameters(policy), "vocab_size": args.vocab_size, "scenes": args.scenes,
        "group_size": args.group_size, "rollouts": args.scenes * args.group_size,
        "agents": int(scn.agents.sim_mask.sum()), "top_k": args.top_k, "repeats": args.repeats,
        "median": med, "variants": meds, "runs": runs, "target_ratio": 2.0,
        "load_average": os.getloadavg()[0],
    }
    out = Path(args.out)
    tag = "" if device.type == "cpu" else f"_{device.type}"
    atomic_write_json(out / f"bench_posttrain{tag}.json", result)
    md = [f"# GRBO iteration cost ({name})", "",
          f"{args.preset} ({result['parameters']:,} parameters, K={args.vocab_size}), {args.scenes} synthetic scenes x "
          f"G={args.group_size} rollouts, {result['agents']} simulated agents, top-k {args.top_k}; median of "
          f"{args.repeats} iterations after a warm-up.", "",
          "| phase | " + " | ".join(meds) + " |", "|---|" + "---|" * len(meds)]
    md += [f"| {k} | " + " | ".join(f"{m[k]:.3f}" for m in meds.values()) + " |" for k in med if k.endswith("_s")]
    md += ["| **iteration / rollout** | " + " | ".join(f"**{m['ratio_iteration_to_rollout']:.2f}**"
                                                       for m in meds.values()) + " |",
           "", f"ratio of a GRBO iteration to the pure rollout cost of its G rollouts (default settings): "
               f"**{med['ratio_iteration_to_rollout']:.2f}** (target < 2); load average {result['load_average']:.1f}"]
    atomic_write_text(out / f"bench_posttrain{tag}.md", "\n".join(md) + "\n")
    print("\n".join(md))


if __name__ == "__main__":
    main()
