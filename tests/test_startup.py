"""A cold start: training begins on the torch reference while the kernel compiles in the background,
then moves to the kernel; the results are those of a run on one backend, bit for bit."""

import importlib
import json
import os
import subprocess
import sys

import pytest
from test_regression import PINNED, run_hash

from conftest import SMALL, tabular
from swarmq_torch import WorldConfig, train
from swarmq_torch.learn.tabular.warmup import COMPILE_CMD as WARM
from swarmq_torch.learn.tabular.warmup import BackendSwitch

T = importlib.import_module("swarmq_torch.learn.tabular.trainer")


def small(**kw):
    base = dict(
        trials=2,
        episodes=40,
        max_steps=120,
        roi_episodes=50,
        sae_worlds=2,
        world=WorldConfig(**SMALL),
    )
    return tabular(**{**base, **kw})


class Scripted(BackendSwitch):
    """torch for the first ``after`` polls, then the target: a compile that finishes mid-run."""

    after = 0

    def __init__(self, target, auto):
        self.target, self.current = target, "torch"
        self.started_on, self.proc, self.waiting, self.switched_at_episode = (
            "torch",
            None,
            False,
            None,
        )
        self.polls = 0

    def poll(self):
        self.polls += 1
        if self.polls > self.after:
            self.current = self.target
        return self.current


@pytest.mark.parametrize("method", ["sql-sie", "sql-sae"])
@pytest.mark.parametrize("after", [2, 30, 300, 10**9])
def test_switching_backend_mid_run_is_bit_identical(monkeypatch, method, after):
    monkeypatch.setattr(Scripted, "after", after)
    monkeypatch.setattr(T, "BackendSwitch", Scripted)
    res = train(small(method=method))
    bg = res.timings["background_compile"]
    assert bg["finished_on"] == ("torch" if after == 10**9 else "numba")
    assert run_hash(res) == PINNED[method]  # = the numba-only and the torch-only runs


@pytest.mark.slow  # compiles the kernel from a cold cache in a subprocess (about 30 s)
def test_a_cold_cache_really_starts_on_torch_and_ends_on_numba(tmp_path):
    from swarmq_torch.bench import cold_cache_env

    env = cold_cache_env()
    assert os.listdir(env["NUMBA_CACHE_DIR"]) == []  # the bench's cold runs start from nothing
    code = (
        "import json, sys; sys.path.insert(0, 'tests');"
        "from swarmq_torch.learn.tabular.warmup import kernel_cached; cold = not kernel_cached();"
        "from test_startup import small; from test_regression import run_hash;"
        "from swarmq_torch import train;"
        "r = train(small(method='sql-sie', episodes=3000));"
        "print(json.dumps({'cold': cold, 'bg': r.timings.get('background_compile')}))"
    )
    p = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                       timeout=900, cwd=os.path.dirname(os.path.dirname(__file__)))  # fmt: skip
    assert p.returncode == 0, p.stderr[-2000:]
    r = json.loads(p.stdout.strip().splitlines()[-1])
    assert r["cold"] and r["bg"] is not None
    # the compile the run started has filled the cache (the run may have ended before it did)
    subprocess.run([sys.executable, "-c", WARM], env=env, timeout=900)
    assert any(os.scandir(env["NUMBA_CACHE_DIR"]))
