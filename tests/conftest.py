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
