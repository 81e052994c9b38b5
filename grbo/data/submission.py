"""WOSAC submissions: ``SimAgentsChallengeSubmission`` protos built from rollouts, validated by
the official shape rules, sharded, packed as ``.tar.gz`` and parsed back.

Official rules (waymo-open-dataset ``sim_agents/submission_specs.py``), checked before anything
is written: each ``ScenarioRollouts`` has its ``scenario_id`` and exactly 32 joint scenes; every
joint scene holds one trajectory for each object valid at step 10 of the scenario (no missing
object, no object that is not a sim agent; grbo also rejects duplicates); each trajectory has
exactly 80 values of center_x, center_y, center_z and heading (10 Hz, steps 11..90, scene frame,
metres / radians); grbo also requires finite values. Submission metadata must name the account,
method and model size (``"200K"``-style) and answer the lidar / camera / pretraining fields.
"""

from __future__ import annotations

import io
import math
import os
import re
import tarfile
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from grbo.constants import CURRENT_INDEX, NUM_FUTURE_STEPS, WOSAC_ROLLOUTS
from grbo.data import womd_proto as P
from grbo.data.scenario import Scenario
from grbo.errors import DataError
from grbo.fsutil import atomic_write_bytes

SHARD_NAME = "submission.binproto-{:05d}-of-{:05d}"
_PARAMS = re.compile(r"^\d+(\.\d+)?[KMBT]$")


@dataclass(frozen=True)
class SubmissionMetadata:
    """The submission's account and method fields (see ``sim_agents_submission.proto``)."""

    account_name: str
    unique_method_name: str
    num_model_parameters: str  # e.g. "7M"
    authors: Sequence[str] = ()
    affiliation: str = ""
    description: str = ""
    method_link: str = ""
    uses_lidar_data: bool = False
    uses_camera_data: bool = False
    uses_public_model_pretraining: bool = False
    public_model_names: Sequence[str] = ()
    acknowledge_complies_with_closed_loop_requirement: bool = True

    def validate(self) -> SubmissionMetadata:
        if not self.account_name.strip():
            raise DataError(
                "submission metadata: account_name is empty (the e-mail registered at waymo.com/open)"
            )
        if not self.unique_method_name.strip():
            raise DataError("submission metadata: unique_method_name is empty")
        if not _PARAMS.match(self.num_model_parameters):
            raise DataError(
                f"submission metadata: num_model_parameters {self.num_model_parameters!r} is not a "
                f"number with a K/M/B/T suffix (e.g. '7M')"
            )
        return self


def required_object_ids(scn: Scenario) -> list[int]:
    """Object ids WOSAC requires in every joint scene: agents valid at step 10, in track order."""
    ag = scn.agents
    return ag.object_id[0][ag.sim_mask[0]].tolist()


def logged_trajectories(scn: Scenario, num_rollouts: int = WOSAC_ROLLOUTS) -> torch.Tensor:
    """Log replay as rollouts: [G, A_sim, 80, 4] (x, y, z, heading) of the sim agents, each
    invalid future step holding the last valid pose (a format sample and an oracle baseline)."""
    ag = scn.agents
    sim = ag.sim_mask[0]
    pose = torch.cat([ag.xyz[0][sim], ag.heading[0][sim, :, None]], -1)  # [A, T, 4]
    valid = ag.valid[0][sim]
    t = torch.arange(pose.shape[1])
    last = torch.where(valid, t, -1).cummax(1).values.clamp(min=0)  # last valid step so far
    held = torch.gather(pose, 1, last[..., None].expand(-1, -1, 4))
    fut = held[:, CURRENT_INDEX + 1 :]
    return fut[None].expand(num_rollouts, -1, -1, -1).contiguous()


def scenario_rollouts(scn: Scenario, traj, object_ids: Sequence[int] | None = None) -> P.ScenarioRollouts:
    """``ScenarioRollouts`` of one scene. traj [G, N, 80, 4] (x, y, z, heading) or [G, N, 80, 3]
    (x, y, heading; z is then each agent's z at step 10), rows in the order of ``object_ids``
    (default ``required_object_ids(scn)``). Not validated here; see ``validate_scenario_rollouts``."""
    arr = traj.detach().cpu().numpy() if isinstance(traj, torch.Tensor) else np.asarray(traj)
    ids = list(required_object_ids(scn) if object_ids is None else object_ids)
    if arr.ndim != 4 or arr.shape[-1] not in (3, 4) or arr.shape[1] != len(ids):
        raise DataError(
            f"scenario {scn.scenario_id[0]}: rollouts have shape {arr.shape}, expected "
            f"[G, {len(ids)}, {NUM_FUTURE_STEPS}, 4 or 3]"
        )
    if arr.shape[-1] == 3:
        idx = {int(i): k for k, i in enumerate(scn.agents.object_id[0].tolist())}
        z0 = scn.agents.xyz[0, [idx.get(int(i), 0) for i in ids], CURRENT_INDEX, 2].numpy()
        z = np.broadcast_to(z0[None, :, None, None], (*arr.shape[:3], 1))
        arr = np.concatenate([arr[..., :2], z, arr[..., 2:]], -1)
    arr = arr.astype(np.float32)
    out = P.ScenarioRollouts(scenario_id=scn.scenario_id[0])
    for g in range(arr.shape[0]):
        scene = out.joint_scenes.add()
        for n, oid in enumerate(ids):
            tr = scene.simulated_trajectories.add()
            tr.object_id = int(oid)
            tr.center_x.extend(arr[g, n, :, 0].tolist())
            tr.center_y.extend(arr[g, n, :, 1].tolist())
            tr.center_z.extend(arr[g, n, :, 2].tolist())
            tr.heading.extend(arr[g, n, :, 3].tolist())
    return out


def validate_scenario_rollouts(
    sr: P.ScenarioRollouts,
    scn: Scenario | None = None,
    *,
    num_rollouts: int = WOSAC_ROLLOUTS,
    num_steps: int = NUM_FUTURE_STEPS,
) -> None:
    """Raise DataError (naming scenario, joint scene, object, field) unless ``sr`` follows the rules."""
    if not sr.HasField("scenario_id") or not sr.scenario_id:
        raise DataError("ScenarioRollouts: missing scenario_id")
    where = f"scenario {sr.scenario_id}"
    if scn is not None and scn.scenario_id[0] != sr.scenario_id:
        raise DataError(f"{where}: rollouts are for scenario {sr.scenario_id}, scene is {scn.scenario_id[0]}")
    if len(sr.joint_scenes) != num_rollouts:
        raise DataError(f"{where}: {len(sr.joint_scenes)} joint scenes, expected exactly {num_rollouts}")
    required = set(required_object_ids(scn)) if scn is not None else None
    for g, scene in enumerate(sr.joint_scenes):
        seen: set[int] = set()
        for tr in scene.simulated_trajectories:
            for name in ("center_x", "center_y", "center_z", "heading"):
                values = getattr(tr, name)
                if len(values) != num_steps:
                    raise DataError(
                        f"{where}: joint scene {g}, object {tr.object_id}: {name} has "
                        f"{len(values)} values, expected {num_steps}"
                    )
                if not math.isfinite(sum(values)):  # NaN or inf anywhere makes the sum non-finite
                    raise DataError(f"{where}: joint scene {g}, object {tr.object_id}: {name} holds NaN/inf")
            if tr.object_id in seen:
                raise DataError(f"{where}: joint scene {g}: object {tr.object_id} appears twice")
            if required is not None and tr.object_id not in required:
                raise DataError(
                    f"{where}: joint scene {g}: object {tr.object_id} is not a sim agent "
                    f"(not valid at step {CURRENT_INDEX})"
                )
            seen.add(tr.object_id)
        if required is not None and required - seen:
            raise DataError(f"{where}: joint scene {g}: sim agents {sorted(required - seen)} are missing")


def build_submission(
    rollouts: Iterable[P.ScenarioRollouts], meta: SubmissionMetadata
) -> P.SimAgentsChallengeSubmission:
    """One ``SimAgentsChallengeSubmission`` holding ``rollouts`` and the metadata fields."""
    meta.validate()
    sub = P.SimAgentsChallengeSubmission(submission_type=P.SIM_AGENTS_SUBMISSION)
    sub.scenario_rollouts.extend(rollouts)
    for name in (
        "account_name",
        "unique_method_name",
        "num_model_parameters",
        "affiliation",
        "description",
        "method_link",
        "uses_lidar_data",
        "uses_camera_data",
        "uses_public_model_pretraining",
        "acknowledge_complies_with_closed_loop_requirement",
    ):
        setattr(sub, name, getattr(meta, name))
    sub.authors.extend(meta.authors)
    sub.public_model_names.extend(meta.public_model_names)
    return sub


@dataclass
class SubmissionWriter:
    """Streams validated ``ScenarioRollouts`` into shards of ``per_shard`` scenarios under
    ``out_dir``; ``close()`` names them ``submission.binproto-0000k-of-0000n`` and packs them into
    ``out_dir/<archive>`` (tar.gz). Every file is written atomically."""

    out_dir: Path
    meta: SubmissionMetadata
    per_shard: int = 16
    archive: str = "submission.tar.gz"
    _pending: list = field(default_factory=list)
    _parts: list = field(default_factory=list)
    _ids: set = field(default_factory=set)

    def __post_init__(self) -> None:
        self.out_dir = Path(self.out_dir)
        self.meta.validate()

    def add(self, sr: P.ScenarioRollouts, scn: Scenario | None = None) -> None:
        validate_scenario_rollouts(sr, scn)
        if sr.scenario_id in self._ids:
            raise DataError(f"scenario {sr.scenario_id}: rollouts added twice")
        self._ids.add(sr.scenario_id)
        self._pending.append(sr)
        if len(self._pending) >= self.per_shard:
            self._flush()

    def _flush(self) -> None:
        if not self._pending:
            return
        part = self.out_dir / f".part-{len(self._parts):05d}.binproto"
        atomic_write_bytes(part, build_submission(self._pending, self.meta).SerializeToString())
        self._parts.append(part)
        self._pending = []

    def close(self) -> Path:
        self._flush()
        if not self._parts:
            raise DataError("submission: no scenario rollouts were added")
        n = len(self._parts)
        names = []
        for k, part in enumerate(self._parts):
            name = self.out_dir / SHARD_NAME.format(k, n)
            os.replace(part, name)
            names.append(name)
        buf = io.BytesIO()
        with tarfile.open(fileobj=buf, mode="w:gz", compresslevel=1) as tar:  # floats barely compress
            for name in names:
                tar.add(name, arcname=name.name)
        return atomic_write_bytes(self.out_dir / self.archive, buf.getvalue())


def write_submission(
    out_dir: str | os.PathLike,
    items: Iterable[tuple[P.ScenarioRollouts, Scenario | None]],
    meta: SubmissionMetadata,
    *,
    per_shard: int = 16,
    archive: str = "submission.tar.gz",
) -> Path:
    """Validate and write (rollouts, scene) pairs as a sharded, packed submission; returns the archive."""
    w = SubmissionWriter(Path(out_dir), meta, per_shard, archive)
    for sr, scn in items:
        w.add(sr, scn)
    return w.close()


def read_submission(path: str | os.PathLike) -> list[P.SimAgentsChallengeSubmission]:
    """Parse a submission back: a ``.binproto`` shard, a directory of shards, or a ``.tar.gz``."""
    path = Path(path)

    def parse(data: bytes, name: str) -> P.SimAgentsChallengeSubmission:
        try:
            return P.SimAgentsChallengeSubmission.FromString(data)
        except Exception as e:  # DecodeError and upb's RuntimeError
            raise DataError(f"{name}: not a SimAgentsChallengeSubmission proto ({e})") from None

    if path.is_dir():
        return [parse(p.read_bytes(), str(p)) for p in sorted(path.glob("submission.binproto-*"))]
    if tarfile.is_tarfile(path):
        out = []
        with tarfile.open(path, "r:*") as tar:
            for m in sorted(tar.getmembers(), key=lambda m: m.name):
                if m.isfile():
                    out.append(parse(tar.extractfile(m).read(), f"{path}:{m.name}"))
        return out
    return [parse(path.read_bytes(), str(path))]


def rollouts_array(sr: P.ScenarioRollouts) -> tuple[list[int], np.ndarray]:
    """(object ids of the first joint scene, trajectories [G, N, 80, 4] float32 x, y, z, heading);
    every joint scene is reordered to the first one's object order."""
    ids = [t.object_id for t in sr.joint_scenes[0].simulated_trajectories]
    pos = {oid: k for k, oid in enumerate(ids)}
    out = np.zeros((len(sr.joint_scenes), len(ids), NUM_FUTURE_STEPS, 4), dtype=np.float32)
    for g, scene in enumerate(sr.joint_scenes):
        for tr in scene.simulated_trajectories:
            k = pos[tr.object_id]
            out[g, k] = np.stack([tr.center_x, tr.center_y, tr.center_z, tr.heading], -1)
    return ids, out
