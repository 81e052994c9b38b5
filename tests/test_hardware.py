"""bf16 on a CPU without native bfloat16 warns once (it is emulated there, several times slower);
CPU threads: the OpenMP wait policy is left alone and CPU processes split the cores."""

from __future__ import annotations

import os
import subprocess
import sys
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


def test_import_leaves_the_openmp_wait_policy_to_libgomp():
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT")}
    code = "import os, grbo, torch; print(os.environ.get('OMP_WAIT_POLICY', '-'))"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "-"


def test_cpu_processes_split_the_cores_unless_the_user_fixed_the_threads(monkeypatch):
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    assert hardware.split_cpu_threads(2, cpus=2) == 1
    assert hardware.split_cpu_threads(4, cpus=16) == 4
    assert hardware.split_cpu_threads(3, cpus=8) == 2
    assert hardware.split_cpu_threads(3, cpus=2) == 1  # never 0
    assert 1 <= hardware.split_cpu_threads(1) == hardware.cpu_count() <= (os.cpu_count() or 1)
    monkeypatch.setenv("OMP_NUM_THREADS", "2")
    assert hardware.split_cpu_threads(2, cpus=2) is None
