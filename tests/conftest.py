import atexit
import os
import shutil
import tempfile

# Parallel workers (pytest -n) must not share numba's cache folder: each gets its own, removed when
# the worker exits.
if "PYTEST_XDIST_WORKER" in os.environ and "NUMBA_CACHE_DIR" not in os.environ:
    os.environ["NUMBA_CACHE_DIR"] = tempfile.mkdtemp(
        prefix=f"numba-{os.environ['PYTEST_XDIST_WORKER']}-"
    )
    atexit.register(shutil.rmtree, os.environ["NUMBA_CACHE_DIR"], ignore_errors=True)

import pytest
import torch

from swarmq_torch.sim.world import WorldConfig, make_world

torch.set_num_threads(1)


def tiny_world(rows, roi, base, **kw):
    """A hand-built world from ASCII rows (top row first)."""
    return make_world(WorldConfig(ascii_map=rows, roi=roi, base=base, obstacle_density=0.0, **kw))


SMALL = dict(width=12, height=12, agents=4, roi_size=4, base_size=4, seed=3)


@pytest.fixture
def small_cfg():
    return WorldConfig(**SMALL)


def pytest_collection_modifyitems(config, items):
    if torch.cuda.is_available():
        return
    skip = pytest.mark.skip(reason="no CUDA device")
    for item in items:
        if "gpu" in item.keywords:
            item.add_marker(skip)


def tabular(**kw):
    """A tabular config from keyword arguments, those of the task (``max_steps``, ``world``,
    ``rewards``, ``agent_blocking``, ...) gathered into ``task``; ``bonus`` is ``rewards.bonus``."""
    import dataclasses

    from swarmq_torch.learn.tabular.config import TrainConfig
    from swarmq_torch.sim.task import TaskConfig

    names = {f.name for f in dataclasses.fields(TaskConfig)}
    task = {k: kw.pop(k) for k in list(kw) if k in names}
    if "bonus" in kw:
        task["rewards"] = {**(task.get("rewards") or {}), "bonus": kw.pop("bonus")}
    if isinstance(task.get("world"), WorldConfig):
        task["world"] = dataclasses.asdict(task["world"])
    return TrainConfig.from_dict({**kw, "task": task})


def tensorboard_scalars(folder):
    """The TensorBoard event accumulator of the run ``folder``'s logs (skips without tensorboard)."""
    pytest.importorskip("tensorboard")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = list((folder / "logs").rglob("events.out.tfevents*"))
    assert events, "no event files"
    acc = EventAccumulator(str(events[0].parent))
    acc.Reload()
    return acc


def load_script(name: str):
    """``(path, module)`` of the script ``scripts/NAME.py``, to call its functions in this process."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).parents[1] / "scripts" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(f"script_{name}", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return path, mod
