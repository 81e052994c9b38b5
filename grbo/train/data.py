"""Training data: scenes -> filtered samples -> padded batches, in a seed-determined order.

Per sample (reference section 1.1, training only):
- agents not valid at the current step (index 10) are dropped (they are never simulated);
- ``train_mask [A]`` selects the loss agents: every role agent (SDC, tracks_to_predict,
  objects_of_interest) plus others within ``train_mask_radius`` of the AV at the current step with at
  least ``train_min_future`` valid future steps; above ``train_max_num`` the non-role ones are
  subsampled at random (a generator seeded by (seed, epoch, scene index), so workers, ranks and
  resumed runs agree);
- token slots whose start or end is ``max_av_distance`` or more from the AV at that step are made
  invalid (``filter_far_from_av``, applied to the tokens on the training device).

Order: ``EpochBatchSampler`` draws epoch e's permutation from (seed, e) and shards it over DDP
ranks, so batch k of a run is a pure function of (seed, k, rank): a run resumed at global step k
starts at batch k (``start_at``) and sees exactly what the uninterrupted run saw.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import lightning as L
import torch
from torch import Tensor
from torch.utils.data import DataLoader, Dataset

from grbo.constants import CURRENT_INDEX, STEPS_PER_TOKEN
from grbo.data.scenario import AgentTracks, Scenario, collate
from grbo.errors import ConfigError
from grbo.tokens.match import AgentTokens
from grbo.train.config import DataConfig


def mix_seed(*parts: int) -> int:
    """Combine integers into one 63-bit generator seed (splitmix-style; order matters)."""
    h = 0x243F6A8885A308D3
    for p in parts:
        h = (h ^ (int(p) & 0xFFFFFFFFFFFFFFFF)) * 0x9E3779B97F4A7C15 & 0xFFFFFFFFFFFFFFFF
        h ^= h >> 31
    return h & 0x7FFFFFFFFFFFFFFF


# ---- scene sources ------------------------------------------------------------------------------


def open_scenes(cfg: DataConfig, split: str = "train") -> Sequence[Scenario]:
    """Random-access B = 1 scenes for ``split`` ("train" or "val"): a list, or a ScenarioDataset."""
    paths = cfg.train if split == "train" else cfg.val
    if split == "train" and cfg.synthetic is not None:
        from grbo.data.synth import generate

        syn = cfg.synthetic
        return list(generate(syn.num_scenes, syn.seed, density=syn.density))
    if not paths:
        return []
    if cfg.in_memory:
        scenes = _load_all(list(paths))
    else:
        from grbo.data.dataset import ScenarioDataset

        scenes = ScenarioDataset(list(paths))
    if len(scenes) == 0:
        raise ConfigError(f"data.{split}={list(paths)}: no scenes found")
    return scenes


def _load_all(paths: list[str]) -> list[Scenario]:
    try:
        from grbo.data.dataset import load_scenarios
    except ImportError:  # the plain reader does the same for TFRecords
        from grbo.data.womd import read_scenarios as load_scenarios
    return list(load_scenarios(paths))


# ---- per-sample filtering -----------------------------------------------------------------------


@dataclass(frozen=True)
class TrainBatch:
    """Padded scenes and their loss-agent mask."""

    scene: Scenario  # B scenes
    train_mask: Tensor  # [B, A] bool, agents whose tokens enter the loss (False for padding)

    @property
    def num_scenes(self) -> int:
        return self.scene.num_scenes

    def to(self, device: torch.device | str) -> TrainBatch:
        return TrainBatch(self.scene.to(device), self.train_mask.to(device, non_blocking=True))


def select_agents(scn: Scenario, keep: Tensor) -> Scenario:
    """Scene (B = 1) restricted to the agents ``keep [A]`` (bool) in their original order."""
    idx = keep.nonzero().squeeze(-1)
    agents = AgentTracks(**{f.name: getattr(scn.agents, f.name).index_select(1, idx)
                            for f in dataclasses.fields(AgentTracks)})
    return dataclasses.replace(scn, agents=agents)


def loss_agent_mask(scn: Scenario, cfg: DataConfig, gen: torch.Generator) -> Tensor:
    """train_mask [A] bool of a B = 1 scene (rules in the module docstring)."""
    ag = scn.agents
    valid_now = ag.valid[0, :, CURRENT_INDEX] & ag.mask[0]
    role = (ag.is_sdc[0] | ag.to_predict[0] | ag.of_interest[0]) & valid_now
    sdc = ag.is_sdc[0] & valid_now
    if bool(sdc.any()):
        av_xy = ag.xy[0, int(sdc.float().argmax()), CURRENT_INDEX]
        near = (ag.xy[0, :, CURRENT_INDEX] - av_xy).norm(dim=-1) < cfg.train_mask_radius
    else:
        near = torch.ones_like(valid_now)
    future = ag.valid[0, :, CURRENT_INDEX + 1 :].sum(-1) >= cfg.train_min_future
    other = valid_now & ~role & near & future
    room = cfg.train_max_num - int(role.sum())
    if int(other.sum()) > max(room, 0):
        idx = other.nonzero().squeeze(-1)
        chosen = idx[torch.randperm(len(idx), generator=gen)[: max(room, 0)]]
        other = torch.zeros_like(other)
        other[chosen] = True
    return role | other


def prepare_sample(scn: Scenario, cfg: DataConfig, gen: torch.Generator) -> TrainBatch:
    """One training sample (B = 1): current-step agents only, plus their train_mask."""
    if scn.num_scenes != 1:
        raise ValueError(f"prepare_sample: expected one scene, got B={scn.num_scenes}")
    scn = select_agents(scn, scn.agents.valid[0, :, CURRENT_INDEX] & scn.agents.mask[0])
    return TrainBatch(scn, loss_agent_mask(scn, cfg, gen)[None])


def collate_samples(samples: list[TrainBatch]) -> TrainBatch:
    """Pad and stack samples; padded agents get train_mask False."""
    scene = collate([s.scene for s in samples])
    a = scene.agents.mask.shape[1]
    mask = torch.zeros(len(samples), a, dtype=torch.bool)
    for i, s in enumerate(samples):
        mask[i, : s.train_mask.shape[1]] = s.train_mask[0]
    return TrainBatch(scene, mask)


def filter_far_from_av(tokens: AgentTokens, scn: Scenario, max_distance: float) -> AgentTokens:
    """Invalidate token slots whose start or end pose is >= max_distance metres from the AV.

    Uses the logged positions ``scn.agents.xy [B, A, 91, 2]`` at slot boundaries 0, 5, ..., 90; a scene
    without an SDC, or a step where the SDC is not valid, filters nothing. Device-agnostic.
    """
    ag = scn.agents
    b, a = ag.mask.shape
    steps = torch.arange(0, 91, STEPS_PER_TOKEN, device=ag.xyz.device)  # [19] slot boundaries
    sdc = ag.is_sdc & ag.mask
    has = sdc.any(1)  # [B]
    sdc_idx = sdc.float().argmax(1)  # [B]
    bi = torch.arange(b, device=ag.xyz.device)
    av_xy = ag.xy[bi, sdc_idx][:, steps]  # [B, 19, 2]
    av_ok = ag.valid[bi, sdc_idx][:, steps] & has[:, None]  # [B, 19]
    dist = (ag.xy[:, :, steps] - av_xy[:, None]).norm(dim=-1)  # [B, A, 19]
    near = (dist < max_distance) | ~av_ok[:, None]
    keep = near[:, :, :-1] & near[:, :, 1:]  # [B, A, 18] slot s spans boundaries s, s + 1
    return dataclasses.replace(tokens, valid=tokens.valid & keep, gt_valid=tokens.gt_valid & near[:, :, 1:])


# ---- order --------------------------------------------------------------------------------------


MAP_POINT_COST = 0.03  # a map point's training cost relative to one valid agent step (rough, CPU)


def scene_costs(scenes: Sequence[Scenario]) -> list[float] | None:
    """A relative training cost per scene, to balance DDP ranks (``EpochBatchSampler``): valid agent
    steps plus ``MAP_POINT_COST`` per map point for scenes in memory, the encoded size in bytes for a
    ``ScenarioDataset`` (known from its index without reading a scene); None for other sequences."""
    if hasattr(scenes, "record_sizes"):
        return [float(x) for x in scenes.record_sizes()]
    if not isinstance(scenes, list):
        return None
    return [float(s.agents.valid.sum()) + MAP_POINT_COST * float(s.map.point_valid.sum()) for s in scenes]


class EpochBatchSampler:
    """Batches of (scene index, epoch) pairs; epoch e's order is a function of (seed, e) only.

    Each rank takes every ``world_size``-th entry of the permutation (padded by wrap-around so all
    ranks have the same number of batches). With ``costs`` (a relative training cost per scene,
    ``scene_costs``) the scenes of each global batch (the ``batch_size x world_size`` consecutive
    entries that the ranks' batches of one step cover) are instead dealt out so that the ranks'
    summed costs are as even as a greedy deal makes them: a DDP step waits for its slowest rank, and
    real scenes differ several-fold in size. Same scenes per step either way. Each ``iter()`` yields
    the rest of the current epoch and then moves to the next, so Lightning's one ``iter()`` per
    epoch walks epochs in order.
    """

    def __init__(self, num_scenes: int, batch_size: int, *, seed: int, shuffle: bool = True,
                 rank: int = 0, world_size: int = 1, costs: Sequence[float] | None = None) -> None:
        if num_scenes < 1:
            raise ValueError("EpochBatchSampler: no scenes")
        if costs is not None and len(costs) != num_scenes:
            raise ValueError(f"EpochBatchSampler: {len(costs)} costs for {num_scenes} scenes")
        self.num_scenes, self.batch_size, self.seed, self.shuffle = num_scenes, batch_size, seed, shuffle
        self.rank, self.world_size = rank, world_size
        self.costs = None if costs is None else [float(c) for c in costs]
        self.per_rank = -(-num_scenes // world_size)
        self.epoch, self.position = 0, 0

    def __len__(self) -> int:
        """Batches per epoch on this rank."""
        return -(-self.per_rank // self.batch_size)

    def start_at(self, batch: int) -> None:
        """Continue from global batch number ``batch`` (= optimizer steps done, one batch per step)."""
        self.epoch, self.position = divmod(int(batch), len(self))

    def epoch_order(self, epoch: int) -> Tensor:
        """[per_rank] scene indices this rank visits in ``epoch``."""
        n = self.num_scenes
        if self.shuffle:
            perm = torch.randperm(n, generator=torch.Generator().manual_seed(mix_seed(self.seed, epoch)))
        else:
            perm = torch.arange(n)
        total = self.per_rank * self.world_size
        perm = torch.cat([perm, perm[: total - n]]) if total > n else perm
        if self.costs is None or self.world_size == 1:
            return perm[self.rank :: self.world_size]
        step = self.batch_size * self.world_size
        return torch.cat([self._deal(perm[i:i + step]) for i in range(0, total, step)])

    def _deal(self, scenes: Tensor) -> Tensor:
        """This rank's share (len / world_size scenes) of one global batch: largest cost first, each
        to the rank with the least cost so far among those not yet full (ties: lower rank)."""
        assert self.costs is not None
        w = self.world_size
        share = len(scenes) // w
        load, mine = [0.0] * w, [[] for _ in range(w)]
        for j in sorted(scenes.tolist(), key=lambda k: (-self.costs[k], k)):
            r = min((r for r in range(w) if len(mine[r]) < share), key=lambda r: (load[r], r))
            mine[r].append(j)
            load[r] += self.costs[j]
        return torch.tensor(mine[self.rank], dtype=torch.long)

    def __iter__(self) -> Iterator[list[tuple[int, int]]]:
        epoch, start = self.epoch, self.position
        order = self.epoch_order(epoch).tolist()
        self.epoch, self.position = epoch + 1, 0
        for i in range(start, len(self)):
            yield [(j, epoch) for j in order[i * self.batch_size : (i + 1) * self.batch_size]]


class SampleDataset(Dataset):
    """Map-style dataset keyed by (scene index, epoch) -> prepared TrainBatch (B = 1)."""

    def __init__(self, scenes: Sequence[Scenario], cfg: DataConfig, seed: int) -> None:
        self.scenes, self.cfg, self.seed = scenes, cfg, seed

    def __len__(self) -> int:
        return len(self.scenes)

    def __getitem__(self, key: tuple[int, int]) -> TrainBatch:
        idx, epoch = key
        gen = torch.Generator().manual_seed(mix_seed(self.seed, epoch, idx, 1))
        return prepare_sample(self.scenes[idx], self.cfg, gen)


class SceneDataModule(L.LightningDataModule):
    """Train (and optional val) loaders over ``DataConfig``; DDP-aware, resumable order."""

    def __init__(self, cfg: DataConfig, seed: int) -> None:
        super().__init__()
        self.cfg, self.seed = cfg, seed
        self.train_scenes: Sequence[Scenario] | None = None
        self.val_scenes: Sequence[Scenario] = []

    def setup(self, stage: str | None = None) -> None:
        if self.train_scenes is None:
            self.train_scenes = open_scenes(self.cfg, "train")
            self.val_scenes = open_scenes(self.cfg, "val")

    def _loader(self, scenes: Sequence[Scenario], sampler: Any) -> DataLoader:
        w = self.cfg.num_workers
        return DataLoader(SampleDataset(scenes, self.cfg, self.seed), batch_sampler=sampler,
                          collate_fn=collate_samples, num_workers=w, persistent_workers=w > 0,
                          generator=torch.Generator().manual_seed(self.seed))  # keeps global RNG untouched

    def train_dataloader(self) -> DataLoader:
        self.setup()
        assert self.train_scenes is not None
        rank, world = (self.trainer.global_rank, self.trainer.world_size) if self.trainer else (0, 1)
        sampler = EpochBatchSampler(len(self.train_scenes), self.cfg.batch_size, seed=self.seed,
                                    shuffle=self.cfg.shuffle, rank=rank, world_size=world,
                                    costs=scene_costs(self.train_scenes) if world > 1 else None)
        # After a restore, global_step is the number of optimizer steps already taken.
        sampler.start_at(self.trainer.global_step if self.trainer else 0)
        return self._loader(self.train_scenes, sampler)

    def val_dataloader(self) -> DataLoader | list:
        self.setup()
        if not self.val_scenes:
            return []
        rank, world = (self.trainer.global_rank, self.trainer.world_size) if self.trainer else (0, 1)
        sampler = _FixedEpoch(EpochBatchSampler(len(self.val_scenes), self.cfg.batch_size, seed=self.seed,
                                                shuffle=False, rank=rank, world_size=world))
        return self._loader(self.val_scenes, sampler)


class _FixedEpoch:
    """Validation order: always epoch 0 of a non-shuffled sampler."""

    def __init__(self, inner: EpochBatchSampler) -> None:
        self.inner = inner

    def __len__(self) -> int:
        return len(self.inner)

    def __iter__(self) -> Iterator[list[tuple[int, int]]]:
        self.inner.start_at(0)
        return iter(self.inner)
