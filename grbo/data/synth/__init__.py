"""Procedural urban traffic: WOMD-like synthetic scenes around one junction.

``generate_scene(seed, index=0, **options)`` builds one scene (a B = 1 ``Scenario``);
``generate(num, seed, **options)`` yields scenes 0 .. num-1. Scene ``index`` of ``seed`` is a
pure function of ``(seed, index, options)``: its numpy Generator is seeded from the pair.

Options (keyword arguments):
    control: force the junction control, one of ``roads.CONTROLS`` ("signal", "all_way_stop",
        "two_way_stop", "yield"); default random (50 / 20 / 20 / 10 %).
    four_way_prob: probability of a 4-way rather than a T junction (default 0.65).
    density: multiplies the arrival rates (default 1.0; each scene also draws its own 0.6-1.4).
    cyclist_prob: share of outer-lane, non-left-turning arrivals that are cyclists (0.07).
    warmup_s: seconds simulated before the log starts (default 10), so queues and flows settle.

See ``docs/data.md`` for what is modelled and where it differs from real traffic.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterator

import numpy as np

from grbo.constants import NUM_STEPS
from grbo.data.scenario import Scenario
from grbo.data.synth.idm import sample_drivers
from grbo.data.synth.population import junction_rules, sample_pool
from grbo.data.synth.record import choose_sdc, record
from grbo.data.synth.roads import CONTROLS, build_network
from grbo.data.synth.routes import build_routes
from grbo.data.synth.traffic import DT, Simulator

__all__ = ["generate_scene", "generate", "CONTROLS"]

_OPTIONS = {"control", "four_way_prob", "density", "cyclist_prob", "warmup_s"}
MAX_ATTEMPTS = 8


def scenario_id(seed: int, index: int) -> str:
    """16 hex characters, like WOMD ids, derived from (seed, index)."""
    return hashlib.sha1(f"grbo-synth:{seed}:{index}".encode()).hexdigest()[:16]


def generate_scene(seed: int, index: int = 0, **options: object) -> Scenario:
    """One synthetic scene (B = 1), deterministic in (seed, index, options)."""
    unknown = set(options) - _OPTIONS
    if unknown:
        raise ValueError(f"generate_scene: unknown option(s) {sorted(unknown)}; expected {sorted(_OPTIONS)}")
    if seed < 0 or index < 0:
        raise ValueError(f"generate_scene: seed={seed} and index={index} must be >= 0")
    for attempt in range(MAX_ATTEMPTS):
        rng = np.random.default_rng([int(seed), int(index), attempt])
        scn = _attempt(rng, scenario_id(seed, index), options)
        if scn is not None:
            return scn
    raise RuntimeError(
        f"generate_scene(seed={seed}, index={index}): no scene with a moving SDC "
        f"after {MAX_ATTEMPTS} attempts (options {options})"
    )


def generate(num: int, seed: int, **options: object) -> Iterator[Scenario]:
    """Yield ``num`` scenes: ``generate_scene(seed, i, **options)`` for i = 0 .. num-1."""
    for i in range(int(num)):
        yield generate_scene(seed, i, **options)


def _attempt(rng: np.random.Generator, sid: str, options: dict) -> Scenario | None:
    net = build_network(
        rng, four_way_prob=float(options.get("four_way_prob", 0.65)), control=options.get("control")
    )  # type: ignore[arg-type]
    routes = build_routes(net)
    warmup = int(round(float(options.get("warmup_s", 10.0)) / DT))
    total = warmup + NUM_STEPS
    pool = sample_pool(
        net,
        routes,
        total,
        rng,
        density=float(options.get("density", 1.0)),
        cyclist_prob=float(options.get("cyclist_prob", 0.07)),
    )
    drivers = sample_drivers(pool.kind, net.speed_limit, rng)
    gate, stop_rule, prio, conn_state = junction_rules(net, routes, total, rng)
    sim = Simulator(routes, pool, drivers, gate, stop_rule, prio, rng)
    tracks = sim.run(warmup, NUM_STEPS)
    sdc = choose_sdc(tracks, pool, rng)
    if sdc is None:
        return None
    return record(net, routes, pool, tracks, conn_state[:, warmup:], sdc, sid, rng)
