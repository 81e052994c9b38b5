"""The whole story in stages: generate scenes, pre-train, post-train, evaluate, report.

``grbo demo`` (quick profile) and ``grbo reproduce --profile small`` (the paper's tables at small
scale) run the same stages. Every stage writes ``OUT/stages/<name>.json`` when it is done and is
skipped on a re-run, so a killed run resumes per stage (training stages also resume inside).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from grbo.fsutil import atomic_write_json

METHOD_ORDER = ("imitation", "catk", "reinforce", "grbo", "catk+grbo")


@dataclass(frozen=True)
class Profile:
    """Sizes of one pipeline run. Configs are YAML files under ``configs/``, relative to the repo
    or absolute; ``*_overrides`` are dotted ``key=value`` diffs applied on top."""

    name: str
    train_scenes: int
    val_scenes: int
    train_seed: int = 0
    val_seed: int = 1000
    pretrain_overrides: tuple[str, ...] = ()
    posttrain_overrides: dict[str, tuple[str, ...]] = field(default_factory=dict)
    methods: tuple[str, ...] = ("grbo",)
    rollouts: int = 32
    eval_k: int = 48
    safety_fraction: float = 0.1
    eval_seed: int = 0
    gif_scenes: int = 1
    real_methods: tuple[str, ...] | None = None  # methods also evaluated on --real-data (None: all)
    # extra GRBO runs from the imitation model, each evaluated on val: at these KL weights (the beta
    # trade-off) and with these other training seeds (the spread of the GRBO row; seed 0 is the main run)
    beta_sweep: tuple[float, ...] = ()
    grbo_seeds: tuple[int, ...] = ()


def sweep_name(beta: float) -> str:
    """Run / stage name of the beta-sweep GRBO run with KL weight ``beta`` (e.g. ``grbo_beta0.03``)."""
    return f"grbo_beta{beta:g}"


def seed_name(seed: int) -> str:
    """Run / stage name of the GRBO run with training seed ``seed`` (e.g. ``grbo_seed1``)."""
    return f"grbo_seed{seed}"


def _log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


class Pipeline:
    """Runs stages of a profile into ``out``; each stage is skipped when its marker exists."""

    def __init__(self, profile: Profile, out: str | Path, real_data: str | None = None,
                 device: str = "cpu", workers: int = 1) -> None:
        self.p, self.out, self.real_data, self.device = profile, Path(out), real_data, device
        self.workers = workers  # evaluation processes over scenes
        (self.out / "stages").mkdir(parents=True, exist_ok=True)

    # ---- stage bookkeeping ------------------------------------------------------------------
    def stage(self, name: str, fn: Callable[[], dict[str, Any]]) -> dict[str, Any]:
        marker = self.out / "stages" / f"{name.replace('+', '_')}.json"
        if marker.exists():
            _log(f"stage {name}: done earlier, skipped ({marker})")
            return json.loads(marker.read_text())
        _log(f"stage {name}: running")
        t0 = time.time()
        res = fn()
        res["seconds"] = round(time.time() - t0, 1)
        atomic_write_json(marker, res)
        _log(f"stage {name}: done in {res['seconds']} s")
        return res

    # ---- stages -------------------------------------------------------------------------------
    def make_data(self) -> dict[str, Any]:
        from grbo.data.synth import generate
        from grbo.data.womd import write_scenarios

        out = {}
        for split, n, seed in (("train", self.p.train_scenes, self.p.train_seed),
                               ("val", self.p.val_scenes, self.p.val_seed)):
            path = self.out / "data" / f"{split}.tfrecord"
            write_scenarios(path, generate(n, seed))
            out[split] = str(path)
        return out

    def pretrain(self, data: dict[str, Any]) -> dict[str, Any]:
        from grbo.train.config import PretrainConfig, load_config
        from grbo.train.loop import run_pretrain

        overrides = [f"data.train=[{data['train']}]", f"trainer.out_dir={self.out / 'runs' / 'imitation'}",
                     *self.p.pretrain_overrides]
        cfg = load_config(PretrainConfig, _config_path("configs/experiment/pipeline_pretrain.yaml"), overrides)
        res = run_pretrain(cfg, resume=(self.out / "runs" / "imitation" / "checkpoints" / "last.ckpt").exists())
        return {"checkpoint": str(res.policy_path), "metrics": res.metrics, "steps": res.global_step}

    def posttrain(self, method: str, init: str, data: dict[str, Any], extra: tuple[str, ...] = (),
                  run: str | None = None) -> dict[str, Any]:
        """Post-train ``method`` ("grbo", "catk+grbo", ...) from ``init`` into ``runs/<run>`` (default:
        the method's name) on ``data``: {"train": path} (``make_data``) or {"synthetic": {"num_scenes": n,
        "seed": s}} (generated in memory); ``extra`` overrides go last (the beta sweep's ``beta=...``)."""
        from grbo.train.config import load_config
        from grbo.train.posttrain import posttrain
        from grbo.train.posttrain_config import PosttrainConfig

        base = method.split("+")[-1]
        run_dir = self.out / "runs" / (run or method.replace("+", "_"))
        if "synthetic" in data:
            scenes = [f"data.synthetic.{k}={v}" for k, v in data["synthetic"].items()]
        else:
            scenes = [f"data.train=[{data['train']}]"]
        overrides = [f"method={base}", *scenes,
                     *self.p.posttrain_overrides.get(base, ()),
                     *(self.p.posttrain_overrides.get(method, ()) if method != base else ()), *extra]
        cfg = load_config(PosttrainConfig, _config_path(f"configs/experiment/pipeline_{base}.yaml"), overrides)
        res = posttrain(cfg, init, run_dir, resume=(run_dir / "checkpoints" / "last.pt").exists())
        return {"checkpoint": str(res.checkpoint), "run_dir": str(run_dir), "last": res.last_row}

    def evaluate(self, method: str, checkpoint: str, split: str, data_path: str) -> dict[str, Any]:
        from grbo.data.dataset import load_scenarios
        from grbo.evaluation.openloop import evaluate_checkpoint
        from grbo.evaluation.report import write_results

        scenes = load_scenarios(data_path)
        rows = evaluate_checkpoint(checkpoint, scenes, workers=self.workers, device=self.device,
                                   rollouts=self.p.rollouts, sampler_kw={"k": self.p.eval_k, "temperature": 1.0},
                                   seed=self.p.eval_seed)
        out = self.out / "eval" / f"{method.replace('+', '_')}__{split}"
        meta = {"name": method, "checkpoint": checkpoint, "split": split, "rollouts": self.p.rollouts,
                "k": self.p.eval_k, "seed": self.p.eval_seed}
        write_results(out, rows, meta, name=method)
        return {"dir": str(out), "per_scene": rows}

    # ---- the whole run ------------------------------------------------------------------------
    def run(self, jobs: int = 1) -> dict[str, Any]:
        """All stages in order -> the report's paths. ``jobs`` > 1 first runs the independent chains
        after pre-training (one per method, the imitation evaluations, each extra GRBO run) in that
        many processes, threads split between them; the ordered pass then only assembles the report."""
        from grbo.experiments.report import write_report

        data = self.stage("data", self.make_data)
        imitation = self.stage("pretrain", lambda: self.pretrain(data))["checkpoint"]
        if jobs > 1:
            self._run_parallel(jobs)
        ckpts: dict[str, str] = {"imitation": imitation}
        evals: dict[tuple[str, str], list[dict[str, Any]]] = {}
        for m in ("imitation", *self.p.methods):
            self._method(m, data, ckpts, evals)
        extra: dict[str, dict[Any, list[dict[str, Any]]]] = {"beta": {}, "seed": {}}
        for kind, value, name, override in self.variant_runs():
            extra[kind][value] = self.grbo_variant(name, override, imitation, data)
        return self.stage("report", lambda: write_report(self.out, self.p, ckpts, evals, data, extra))

    def _method(self, m: str, data: dict[str, Any], ckpts: dict[str, str],
                evals: dict[tuple[str, str], list[dict[str, Any]]]) -> None:
        """Post-train method ``m`` (not the imitation model: ``ckpts`` holds it) and evaluate it on
        val and, where the profile asks, real scenes; fills ``ckpts`` and ``evals``."""
        if m != "imitation":
            init = ckpts["catk"] if m == "catk+grbo" else ckpts["imitation"]
            ckpts[m] = self.stage(f"posttrain_{m}", lambda: self.posttrain(m, init, data))["checkpoint"]
        splits = {"val": data["val"], **({"real": self.real_data} if self.real_data else {})}
        for split, path in splits.items():
            if split == "real" and self.p.real_methods is not None and m not in self.p.real_methods:
                continue
            res = self.stage(f"eval_{m}_{split}", lambda s=split, p=path: self.evaluate(m, ckpts[m], s, p))
            evals[(m, split)] = res["per_scene"]

    def variant_runs(self) -> list[tuple[str, Any, str, str]]:
        """The profile's extra GRBO runs as (kind "beta" | "seed", value, run name, override)."""
        return ([("beta", b, sweep_name(b), f"beta={b}") for b in self.p.beta_sweep]
                + [("seed", s, seed_name(s), f"seed={s}") for s in self.p.grbo_seeds])

    def chains(self) -> list[str]:
        """Names of the chains after pre-training that depend on nothing but it (``run_chain``)."""
        methods = [m for m in self.p.methods if m != "catk+grbo"]
        return ["imitation", *methods, *(name for _, _, name, _ in self.variant_runs())]

    def run_chain(self, name: str) -> None:
        """Run one chain of ``chains()``: a method with its evaluations (CAT-K followed by
        CAT-K+GRBO, which starts from it), or one extra GRBO run; its stages are marked as usual."""
        data = json.loads((self.out / "stages" / "data.json").read_text())
        ckpts = {"imitation": json.loads((self.out / "stages" / "pretrain.json").read_text())["checkpoint"]}
        variants = {run: override for _, _, run, override in self.variant_runs()}
        if name in variants:
            self.grbo_variant(name, variants[name], ckpts["imitation"], data)
            return
        for m in [name, *(["catk+grbo"] if name == "catk" and "catk+grbo" in self.p.methods else [])]:
            self._method(m, data, ckpts, {})

    def _run_parallel(self, jobs: int) -> None:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        import torch

        threads = max(1, torch.get_num_threads() // jobs)
        workers = max(1, self.workers // jobs)
        _log(f"{len(self.chains())} chains in {jobs} processes ({threads} threads, {workers} eval workers each)")
        args = (self.p, str(self.out), self.real_data, self.device, workers, threads)
        with ProcessPoolExecutor(jobs, mp_context=mp.get_context("spawn")) as pool:
            futures = [pool.submit(_chain_worker, *args, name) for name in self.chains()]
            for f in futures:
                f.result()  # the first failure is raised once the others are done

    def grbo_variant(self, name: str, override: str, init: str, data: dict[str, Any]) -> list[dict[str, Any]]:
        """Post-train GRBO with one ``override`` into ``runs/<name>`` and evaluate it on val (two
        stages) -> its per-scene rows."""
        ck = self.stage(f"posttrain_{name}", lambda: self.posttrain("grbo", init, data, extra=(override,),
                                                                   run=name))["checkpoint"]
        return self.stage(f"eval_{name}_val", lambda: self.evaluate(name, ck, "val", data["val"]))["per_scene"]


def _chain_worker(profile: Profile, out: str, real_data: str | None, device: str, workers: int, threads: int,
                  name: str) -> None:
    """Process entry of ``Pipeline.run_chain`` (parallel runs)."""
    import torch

    torch.set_num_threads(threads)
    Pipeline(profile, out, real_data=real_data, device=device, workers=workers).run_chain(name)


def _config_path(rel: str) -> Path:
    """A config shipped in the repository (``configs/...``), found from the package location or cwd."""
    here = Path(__file__).resolve().parents[2] / rel
    if here.exists():
        return here
    cwd = Path.cwd() / rel
    if cwd.exists():
        return cwd
    from grbo.errors import ConfigError

    raise ConfigError(f"config {rel} not found beside the package ({here}) or in {Path.cwd()}")


def profile_dict(p: Profile) -> dict[str, Any]:
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(p).items()}
