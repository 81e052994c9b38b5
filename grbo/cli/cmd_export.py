"""``grbo export-wosac``: a leaderboard-ready WOSAC submission from a checkpoint.

    grbo export-wosac --checkpoint CKPT --data PATH... --out DIR --account-name ME@MAIL \\
        --method-name NAME --authors "A. Author" --affiliation LAB \\
        --acknowledge-complies-with-closed-loop-requirement

Every scene gets 32 joint rollouts of 8 s (80 steps at 10 Hz, steps 11..90) for exactly the
agents valid at step 10, from the shared rollout engine (``grbo.evaluation.openloop``). Each
scene's ``ScenarioRollouts`` is checked against the official shape rules
(``grbo.data.submission.validate_scenario_rollouts``) before its bytes are written.

Streaming: one scene is in memory at a time. Shards are written into a hidden staging folder
inside ``--out`` (rollouts appended as they come, the metadata fields appended when a shard is
full, so each shard is byte-identical to the canonical serialization of the whole message);
only when every scene has passed are the shards (``submission.binproto-0000k-of-0000n``) and the
``submission.tar.gz`` that packs them moved into ``--out``. A failed rule stops the export with
an error naming the scene, and leaves ``--out`` as it was.
"""

from __future__ import annotations

import argparse
import os
import shutil
import tarfile
import tempfile
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from grbo.constants import WOSAC_ROLLOUTS
from grbo.errors import DataError, GrboError

SHARD_GLOB = "submission.binproto-*"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "export-wosac",
        help="write a WOSAC leaderboard submission (sharded protos + tar.gz)",
        description="Roll out a checkpoint on every scene (32 joint rollouts of 80 steps for the agents "
        "valid at step 10), validate each scene against the official shape rules and write "
        "SimAgentsChallengeSubmission shards and submission.tar.gz into --out.",
    )
    p.add_argument("--checkpoint", required=True, help="a grbo checkpoint (.pt)")
    p.add_argument(
        "--data", required=True, nargs="+", help="Scenario TFRecords, globs, folders or a prepared cache"
    )
    p.add_argument("--out", required=True, help="output folder (created if missing)")
    p.add_argument(
        "--rollouts", type=int, default=WOSAC_ROLLOUTS, help="rollouts per scene (WOSAC requires 32)"
    )
    p.add_argument("--sampler", default="top_k", help="sampler name (default top_k)")
    p.add_argument("--k", type=int, default=48, help="top-k (CAT-K's WOSAC setting: 48)")
    p.add_argument("--temperature", type=float, default=1.0)
    p.add_argument(
        "--seed", type=int, default=0, help="base seed; each scene's seed derives from it and its id"
    )
    p.add_argument("--shard-size", type=int, default=300, help="scenes per shard file (default 300)")
    p.add_argument("--max-scenes", type=int, default=None, help="export only the first N scenes (a dry run)")
    p.add_argument("--device", default="cpu", help="torch device, e.g. cuda")
    p.add_argument("--overwrite", action="store_true", help="replace a submission already in --out")
    m = p.add_argument_group("submission metadata (SimAgentsChallengeSubmission fields)")
    m.add_argument("--account-name", required=True, help="the e-mail registered at waymo.com/open")
    m.add_argument("--method-name", required=True, help="unique_method_name on the leaderboard")
    m.add_argument("--authors", nargs="+", default=[], help="author names")
    m.add_argument("--affiliation", default="")
    m.add_argument("--description", default="")
    m.add_argument("--method-link", default="", help="paper or code URL")
    m.add_argument("--uses-lidar-data", action="store_true")
    m.add_argument("--uses-camera-data", action="store_true")
    m.add_argument("--uses-public-model-pretraining", action="store_true")
    m.add_argument("--public-model-names", nargs="*", default=[], help="pretrained public models used")
    m.add_argument(
        "--num-model-parameters",
        default=None,
        help="model size with a K/M/B/T suffix, e.g. 7M (default: counted from the checkpoint)",
    )
    m.add_argument(
        "--acknowledge-complies-with-closed-loop-requirement",
        action="store_true",
        help="required: the agents were simulated closed-loop, as the challenge rules demand",
    )
    p.set_defaults(func=run)


def format_num_parameters(n: int) -> str:
    """A parameter count in the submission's ``"7M"`` style: 53196 -> "53.2K", 1161216 -> "1.16M"."""
    for suffix, scale in (("K", 1e3), ("M", 1e6), ("B", 1e9)):
        text = f"{n / scale:.3g}"
        if float(text) < 1000:  # 999_600 rounds to "1e+03" K: say "1M" instead
            return f"{text}{suffix}"
    return f"{n / 1e12:.3g}T" if n < 1e15 else f"{n / 1e12:.0f}T"


def rollouts_from_arrays(scn: Any, arrays: dict[str, np.ndarray]) -> Any:
    """``ScenarioRollouts`` of one scene from WOSAC arrays (x, y, z, heading [G, N, 80] float32,
    object_ids [N]; the layout of ``grbo.evaluation.openloop.wosac_arrays``). Not validated."""
    from grbo.data.submission import scenario_rollouts

    for key in ("x", "y", "z", "heading", "object_ids"):
        if key not in arrays:
            raise DataError(f"scenario {scn.scenario_id[0]}: rollout arrays lack '{key}'")
    parts = [np.asarray(arrays[k], dtype=np.float32) for k in ("x", "y", "z", "heading")]
    if len({a.shape for a in parts}) != 1:
        raise DataError(
            f"scenario {scn.scenario_id[0]}: x, y, z, heading have shapes "
            f"{[a.shape for a in parts]}; expected one [G, N, 80] shape"
        )
    traj = np.stack(parts, -1)
    return scenario_rollouts(scn, traj, object_ids=[int(i) for i in np.asarray(arrays["object_ids"])])


@dataclass
class StreamingSubmissionWriter:
    """Validated ``ScenarioRollouts`` streamed into staged shards of ``shard_size`` scenes.

    ``add`` validates and appends one scene; ``commit`` names the shards ``-0000k-of-0000n``, packs
    them into ``archive`` and moves everything into ``out_dir``; ``abort`` removes the staging
    folder. Use as a context manager: an exception inside aborts, a clean exit commits.
    """

    out_dir: Path
    meta: Any  # grbo.data.submission.SubmissionMetadata
    shard_size: int = 300
    archive: str = "submission.tar.gz"
    num_rollouts: int = WOSAC_ROLLOUTS
    shards: list[Path] = field(default_factory=list)
    scenes: int = 0
    _stage: Path | None = None
    _file: BinaryIO | None = None
    _in_shard: int = 0
    _ids: set[str] = field(default_factory=set)
    _trailer: bytes = b""

    def __post_init__(self) -> None:
        from grbo.data.submission import build_submission

        if self.shard_size < 1:
            raise GrboError(f"shard size {self.shard_size}: must be >= 1")
        self.out_dir = Path(self.out_dir)
        self._trailer = build_submission([], self.meta.validate()).SerializeToString()  # metadata fields only
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self._stage = Path(tempfile.mkdtemp(dir=self.out_dir, prefix=".grbo-export-"))

    def add(self, sr: Any, scn: Any = None) -> None:
        """Validate one scene's rollouts (official rules; ``scn`` gives the required agents) and
        append them to the open shard."""
        from grbo.data import womd_proto as P
        from grbo.data.submission import validate_scenario_rollouts

        validate_scenario_rollouts(sr, scn, num_rollouts=self.num_rollouts)
        if sr.scenario_id in self._ids:
            raise DataError(
                f"scenario {sr.scenario_id}: appears twice in the data; a submission holds each scene once"
            )
        self._ids.add(sr.scenario_id)
        one = P.SimAgentsChallengeSubmission()
        one.scenario_rollouts.append(sr)
        if self._file is None:
            path = self._stage / f".part-{len(self.shards):05d}"
            self.shards.append(path)
            self._file = open(path, "wb")  # noqa: SIM115 (closed in _close_shard)
        self._file.write(one.SerializeToString())  # field 1 element: tag, length, message
        self._in_shard += 1
        self.scenes += 1
        if self._in_shard >= self.shard_size:
            self._close_shard()

    def _close_shard(self) -> None:
        if self._file is None:
            return
        self._file.write(self._trailer)  # fields 2..14 after field 1: the canonical order
        self._file.flush()
        os.fsync(self._file.fileno())
        self._file.close()
        self._file, self._in_shard = None, 0

    def commit(self) -> Path:
        """Finish: final shard names, the tar.gz, then move all into ``out_dir``; returns the archive."""
        self._close_shard()
        if not self.shards:
            raise DataError("submission: no scenes were exported")
        from grbo.data.submission import SHARD_NAME

        n = len(self.shards)
        named = []
        for k, part in enumerate(self.shards):
            dst = part.with_name(SHARD_NAME.format(k, n))
            os.replace(part, dst)
            named.append(dst)
        tar_tmp = self._stage / self.archive
        with tarfile.open(
            tar_tmp, mode="w:gz", compresslevel=1
        ) as tar:  # streams from disk; floats barely compress
            for shard in named:
                tar.add(shard, arcname=shard.name)
        for shard in named:
            os.replace(shard, self.out_dir / shard.name)
        archive = self.out_dir / self.archive
        os.replace(tar_tmp, archive)
        self.shards = [self.out_dir / s.name for s in named]
        self._cleanup()
        return archive

    def abort(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None
        self._cleanup()

    def _cleanup(self) -> None:
        if self._stage is not None and self._stage.exists():
            shutil.rmtree(self._stage, ignore_errors=True)
        self._stage = None

    def __enter__(self) -> StreamingSubmissionWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:  # noqa: ANN001
        if exc_type is not None:
            self.abort()


def export_rollouts(
    items: Iterable[tuple[Any, dict[str, np.ndarray]]],
    out_dir: str | os.PathLike,
    meta: Any,
    *,
    shard_size: int = 300,
    archive: str = "submission.tar.gz",
    overwrite: bool = False,
    num_rollouts: int = WOSAC_ROLLOUTS,
    progress: bool = False,
) -> StreamingSubmissionWriter:
    """Write (scene, WOSAC arrays) pairs as a validated, sharded, packed submission in ``out_dir``.

    items: an iterable (consumed lazily) of (B = 1 ``Scenario``, arrays with x, y, z, heading
    [G, N, 80] and object_ids [N]). Raises DataError naming the scene on the first failed rule;
    ``out_dir`` is then left as it was. Returns the committed writer (``.shards``, ``.scenes``).
    """
    from tqdm import tqdm

    out = Path(out_dir)
    old = sorted(out.glob(SHARD_GLOB)) + ([out / archive] if (out / archive).exists() else [])
    if old and not overwrite:
        raise GrboError(
            f"{out} already holds a submission ({old[0].name}, ...); pass --overwrite or choose another --out"
        )
    bar = tqdm(desc="export-wosac", unit="scene", disable=not progress, dynamic_ncols=True)
    with bar, StreamingSubmissionWriter(out, meta, shard_size, archive, num_rollouts) as w:
        for scn, arrays in items:
            scn = scn.to("cpu")
            sid = scn.scenario_id[0]
            try:
                w.add(rollouts_from_arrays(scn, arrays), scn)
            except DataError as e:
                raise DataError(
                    f"scene {w.scenes + 1} ({sid}) breaks a submission rule, export stopped and "
                    f"nothing written to {out}: {e}"
                ) from None
            bar.update(1)
            bar.set_postfix(shards=len(w.shards))
        w.commit()
    for stale in set(old) - set(w.shards) - {out / archive}:  # an older submission with another shard count
        stale.unlink()
    return w


def _metadata(args: argparse.Namespace, num_params: str) -> Any:
    from grbo.data.submission import SubmissionMetadata

    if not args.acknowledge_complies_with_closed_loop_requirement:
        raise GrboError(
            "--acknowledge-complies-with-closed-loop-requirement is required: the Sim Agents "
            "Challenge accepts only closed-loop simulations (grbo's rollouts are closed-loop)"
        )
    return SubmissionMetadata(
        account_name=args.account_name,
        unique_method_name=args.method_name,
        num_model_parameters=num_params,
        authors=tuple(args.authors),
        affiliation=args.affiliation,
        description=args.description,
        method_link=args.method_link,
        uses_lidar_data=args.uses_lidar_data,
        uses_camera_data=args.uses_camera_data,
        uses_public_model_pretraining=args.uses_public_model_pretraining,
        public_model_names=tuple(args.public_model_names),
        acknowledge_complies_with_closed_loop_requirement=True,
    ).validate()


def _sampler_kw(args: argparse.Namespace) -> dict[str, Any]:
    if args.sampler == "top_k":
        return {"k": args.k, "temperature": args.temperature}
    return {} if args.sampler == "argmax" else {"temperature": args.temperature}


def _scenes(data: list[str], limit: int | None) -> Iterable[Any]:
    from grbo.data.dataset import ScenarioStream

    stream = ScenarioStream(data if len(data) > 1 else data[0])
    if not stream.files:
        raise DataError(f"--data {' '.join(data)}: no scenario files found")
    for i, scn in enumerate(stream):
        if limit is not None and i >= limit:
            return
        yield scn


def run(args: argparse.Namespace) -> int:
    from grbo.evaluation.openloop import rollout_scenes
    from grbo.model.checkpoint import load_policy

    if args.rollouts != WOSAC_ROLLOUTS:
        raise GrboError(
            f"--rollouts {args.rollouts}: a WOSAC submission needs exactly {WOSAC_ROLLOUTS} "
            f"joint rollouts per scene"
        )
    if args.shard_size < 1:
        raise GrboError(f"--shard-size {args.shard_size}: must be >= 1")
    _metadata(args, args.num_model_parameters or "1K")  # fail on bad metadata before loading anything
    policy, _vocab, _extra = load_policy(args.checkpoint, device=args.device)
    n_params = args.num_model_parameters or format_num_parameters(sum(p.numel() for p in policy.parameters()))
    meta = _metadata(args, n_params)
    t0 = time.time()
    items = rollout_scenes(
        policy,
        _scenes(args.data, args.max_scenes),
        rollouts=args.rollouts,
        sampler=args.sampler,
        sampler_kw=_sampler_kw(args),
        seed=args.seed,
        device=args.device,
    )
    w = export_rollouts(
        items, args.out, meta, shard_size=args.shard_size, overwrite=args.overwrite, progress=True
    )
    out = Path(args.out)
    size = (out / w.archive).stat().st_size
    print(
        f"exported {w.scenes} scene(s) x {args.rollouts} rollouts in {time.time() - t0:.1f} s "
        f"(model size {n_params})"
    )
    print(f"shards: {len(w.shards)} x {SHARD_GLOB} in {out}")
    print(
        f"submission: {out / w.archive} ({size / 1e6:.1f} MB) -- upload it on the Sim Agents Challenge page"
    )
    return 0
