"""bf16 on a CPU without native bfloat16 warns once (it is emulated there, several times slower)."""

from __future__ import annotations

import warnings

import pytest

from grbo import hardware


def test_slow_bf16_warns_once_per_use_and_never_on_fast_cpus_or_gpus(monkeypatch):
    monkeypatch.setattr(hardware, "_warned", set())
    monkeypatch.setattr(hardware, "cpu_has_fast_bf16", lambda: False)
    with pytest.warns(RuntimeWarning, match="rollouts: bf16 was asked for, but this CPU has no native"):
        hardware.warn_if_slow_bf16("cpu", "rollouts")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        hardware.warn_if_slow_bf16("cpu", "rollouts")  # once only
        hardware.warn_if_slow_bf16("cuda", "pre-training")  # a GPU is never warned about
        monkeypatch.setattr(hardware, "cpu_has_fast_bf16", lambda: True)
        hardware.warn_if_slow_bf16("cpu", "pre-training")

