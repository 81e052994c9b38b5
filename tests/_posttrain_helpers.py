"""Small synthetic scenes and tiny policies for the post-training tests (built in code)."""

from __future__ import annotations

import dataclasses

import torch

from grbo.train.posttrain_config import PosttrainConfig, PosttrainDataConfig

# A deliberately small model so that rollouts and updates take a fraction of a second on a CPU.
TINY_MODEL = dict(hidden_dim=32, num_freq_bands=8, num_agent_layers=2, num_map_layers=1, dropout=0.0,
                  hist_drop_prob=0.0, pl2pl_max_neighbors=16, pl2a_max_neighbors=16, a2a_max_neighbors=8)


def synthetic_scenes(num: int, seed: int, max_agents: int) -> list:
    from grbo.data.synth import generate
    from grbo.train.posttrain import _limit_agents

    return [_limit_agents(s, max_agents) for s in generate(num, seed)]


def tiny_policy(scenes: list, vocab_size: int = 128, seed: int = 0):
    """(policy, vocab): a vocabulary built from ``scenes`` and an untrained tiny SmartPolicy."""
    from grbo.model.config import ModelConfig
    from grbo.model.policy import SmartPolicy
    from grbo.tokens.build import BuildConfig, build_vocab

    vocab = build_vocab(scenes, BuildConfig(size=vocab_size, fill_pool=5000))
    torch.manual_seed(seed)
    policy = SmartPolicy(ModelConfig.preset("nano", vocab_size=vocab_size, **TINY_MODEL), vocab)
    return policy, vocab


def pretrain(policy, scenes: list, steps: int, lr: float = 3e-3) -> list[float]:
    """Teacher-forced next-token prediction on all scenes at once; returns the loss curve."""
    from grbo.data.scenario import collate
    from grbo.train.losses import next_token_loss

    inp = policy.prepare(collate(scenes))
    opt = torch.optim.AdamW(policy.parameters(), lr=lr)
    losses = []
    policy.train()
    for _ in range(steps):
        out = next_token_loss(policy(inp), inp.token, inp.valid, inp.sim_mask, label_smoothing=0.0)
        opt.zero_grad()
        out.loss.backward()
        opt.step()
        losses.append(float(out.loss.detach()))
    policy.eval()
    return losses


def small_config(**kw) -> PosttrainConfig:
    data = PosttrainDataConfig(subset=kw.pop("subset", 1.0))
    base = PosttrainConfig(device="cpu", group_size=4, top_k=8, effective_batch=2, micro_batch=1, epochs=2,
                           lr=1e-3, lr_schedule="constant", data=data, freeze=())
    return dataclasses.replace(base, **kw)
