"""torch's thread pool follows ``OMP_NUM_THREADS``: ``torch.set_num_threads`` overrides the
environment, and a replica or build started with ``OMP_NUM_THREADS=1`` beside others on
the same cores ran a pool per core anyway (OpenMP threads barrier-waiting on a
descheduled sibling: a 25x slower map build was measured). Each case runs in its own
interpreter, since torch's pool is per process."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from app.config import Settings
from app.domain.threads import default_torch_threads
from app.main import localizer_config

ROOT = Path(__file__).resolve().parents[2]
PROBE = (
    "import torch; from app.domain.threads import configure_torch_threads as c; "
    "print(c(), torch.get_num_threads())"
)


def test_a_process_started_with_omp_num_threads_1_runs_torch_on_one_thread() -> None:
    env = dict(os.environ, OMP_NUM_THREADS="1")
    out = subprocess.run([sys.executable, "-c", PROBE], env=env, cwd=ROOT,
                         capture_output=True, text=True, check=True).stdout  # fmt: skip
    assert out.split() == ["1", "1"]


def test_omp_num_threads_is_the_default(monkeypatch: pytest.MonkeyPatch) -> None:
    for value, n in (("1", 1), ("3", 3), (" 2 ", 2)):
        monkeypatch.setenv("OMP_NUM_THREADS", value)
        assert default_torch_threads() == n


@pytest.mark.parametrize("omp", [None, "", "auto", "0"], ids=["unset", "empty", "word", "zero"])
def test_without_a_usable_omp_num_threads_it_is_cores_at_most_4(
    omp: str | None, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    if omp is not None:
        monkeypatch.setenv("OMP_NUM_THREADS", omp)
    assert default_torch_threads() == max(1, min(4, os.cpu_count() or 1))


def test_the_setting_reaches_the_localizer(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CREDLOC_LOCALIZER__TORCH_THREADS", "1")
    assert localizer_config(Settings()).torch_threads == 1
    monkeypatch.delenv("CREDLOC_LOCALIZER__TORCH_THREADS")
    assert localizer_config(Settings()).torch_threads is None
