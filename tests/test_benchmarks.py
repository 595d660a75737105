"""The benchmark functions of sttcbf_gym.benchmarks (one short smoke run; the figures
themselves come from scripts/benchmark.py, never from timing asserts)."""

from __future__ import annotations

import pytest

from sttcbf_gym.benchmarks import benchmark_vector


@pytest.mark.slow
def test_benchmark_vector_smoke(capsys: pytest.CaptureFixture[str]) -> None:
    res = benchmark_vector(sizes=(1, 16), min_time=0.02, warmup_steps=5)
    for n in (1, 16):
        row = res["omni_vector"][n]
        assert row["unshielded"]["cpu"] > 0 and row["shielded"]["wall"] > 0
        assert row["shield_us_per_env"] > 0
    assert res["cartpole"]["single"]["wall"] > 0 and res["cartpole"]["vector_16"]["wall"] > 0
    print(res)
