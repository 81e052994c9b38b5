"""WOSAC likelihood estimators: histograms for time series, Bernoulli for indications.

Follows the official ``estimators`` module: a feature's simulated distribution per object is a
histogram of its values over rollouts (and over steps when ``independent_timesteps``), smoothed
by an additive pseudocount; each logged value is scored by the log-probability of its bin.
Values are clipped to [min, max]; the bin is ``searchsorted_right(edges, v) - 1`` clamped to
the last bin (so ``max`` falls in the last bin), and NaN falls in the last bin as well.
All arithmetic is float32 like the official code.
"""

from __future__ import annotations

import torch
from torch import Tensor


def histogram_bins(values: Tensor, min_val: float, max_val: float, num_bins: int) -> Tensor:
    """Bin index of each value [...] -> [...] int64 in [0, num_bins)."""
    edges = torch.linspace(min_val, max_val, num_bins + 1, dtype=torch.float64).float().to(values.device)
    v = values.float().clamp(torch.tensor(min_val).float().item(), torch.tensor(max_val).float().item())
    b = torch.searchsorted(edges, v.contiguous(), right=True) - 1
    b = b.clamp(0, num_bins - 1)
    return torch.where(torch.isnan(v), torch.full_like(b, num_bins - 1), b)


def histogram_log_prob(
    log_values: Tensor, sim_values: Tensor, min_val: float, max_val: float, num_bins: int, pseudocount: float
) -> Tensor:
    """log_values [B, L], sim_values [B, S] -> [B, L] log-likelihood of each log value under the
    smoothed histogram of the B-th row of ``sim_values``."""
    sim_bins = histogram_bins(sim_values, min_val, max_val, num_bins)
    counts = torch.zeros(sim_values.shape[0], num_bins, dtype=torch.float32, device=sim_values.device)
    counts.scatter_add_(1, sim_bins, torch.ones_like(sim_bins, dtype=torch.float32))
    counts = counts + float(pseudocount)  # python scalar: added in float32, on any device
    logp = torch.log(counts) - torch.log(counts.sum(1, keepdim=True))
    return logp.gather(1, histogram_bins(log_values, min_val, max_val, num_bins))


def bernoulli_log_prob(log_values: Tensor, sim_values: Tensor, pseudocount: float) -> Tensor:
    """Boolean log_values [B, L], sim_values [B, S] -> [B, L]: a two-bin histogram on [-0.5, 1.5]."""
    return histogram_log_prob(log_values.float(), sim_values.float(), -0.5, 1.5, 2, pseudocount)


def log_likelihood_timeseries(cfg, log_values: Tensor, sim_values: Tensor) -> Tensor:  # noqa: ANN001
    """Official ``log_likelihood_estimate_timeseries``.

    cfg: a ``FeatureConfig``; log_values [E, T], sim_values [R, E, T] -> [E, T]. With independent
    time steps each object's distribution pools all R*T simulated values, else one per step.
    """
    r, e, t = sim_values.shape
    if tuple(log_values.shape) != (e, t):
        raise ValueError(f"log values must be [{e}, {t}], got {tuple(log_values.shape)}")
    if cfg.independent_timesteps:
        sim = sim_values.permute(1, 0, 2).reshape(e, r * t)
        log = log_values
    else:
        sim = sim_values.permute(1, 2, 0).reshape(e * t, r)
        log = log_values.reshape(e * t, 1)
    if cfg.estimator == "histogram":
        ll = histogram_log_prob(log, sim, cfg.min_val, cfg.max_val, cfg.num_bins, cfg.pseudocount)
    elif cfg.estimator == "bernoulli":
        ll = bernoulli_log_prob(log, sim, cfg.pseudocount)
    else:
        raise ValueError(f"unknown estimator {cfg.estimator!r} (expected 'histogram' or 'bernoulli')")
    return ll.reshape(e, t)


def log_likelihood_scenario_level(cfg, log_values: Tensor, sim_values: Tensor) -> Tensor:  # noqa: ANN001
    """Per-object (time-agnostic) values: log_values [E], sim_values [R, E] -> [E]."""
    return log_likelihood_timeseries(cfg, log_values[:, None], sim_values[..., None])[:, 0]
