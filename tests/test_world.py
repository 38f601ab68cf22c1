import json

import numpy as np
import pytest

from swarmq_torch.sim.world import (
    DOWN,
    LEFT,
    RIGHT,
    UP,
    World,
    WorldConfig,
    bottleneck_assignment,
    make_world,
    parse_ascii,
)


def test_action_constants_and_state_index():
    assert (UP, DOWN, LEFT, RIGHT) == (0, 1, 2, 3)
    w = make_world(
        WorldConfig(width=5, height=7, agents=1, roi_size=2, base_size=2, obstacle_density=0)
    )
    assert w.state(3, 4) == 3 * 7 + 4
    assert w.xy(25) == (3, 4)


def test_paper_default_world():
    w = make_world(WorldConfig())
    assert (w.width, w.height, w.n_agents) == (50, 50, 16)
    assert w.roi == (42, 42, 8, 8)  # the paper's [43, 50]^2, 1-indexed
    assert w.base == (0, 0, 8, 8)
    assert int(w.obstacles.sum()) == 125  # 5 % of 2500
    tx = sorted({int(x) for x in w.targets[:, 0]})
    ty = sorted({int(y) for y in w.targets[:, 1]})
    assert tx == [43, 45, 47, 49] and ty == [43, 45, 47, 49]
    assert sorted({int(x) for x in w.starts[:, 0]}) == [0, 2, 4, 6]
    assert sorted({int(y) for y in w.starts[:, 1]}) == [0, 2, 4, 6]
    # No obstacle in the base or the ROI.
    assert not w.obstacles[0:8, 0:8].any() and not w.obstacles[42:50, 42:50].any()
    d = w.distance_matrix()
    assert (d >= 0).all()


def test_same_seed_same_map_and_other_seed_other_map():
    a = make_world(WorldConfig(seed=7))
    b = make_world(WorldConfig(seed=7))
    c = make_world(WorldConfig(seed=8))
    assert a == b
    assert not np.array_equal(a.obstacles, c.obstacles)


@pytest.mark.parametrize(
    "formation,K", [("box", 9), ("line", 4), ("wedge", 7), ("ring", 12), ("box", 1)]
)
def test_formations_fit_roi(formation, K):
    w = make_world(WorldConfig(formation=formation, agents=K))
    assert w.n_agents == K
    for x, y in w.targets:
        assert w.in_rect(w.roi, x, y)
    assert len({tuple(t) for t in w.targets.tolist()}) == K


def test_explicit_targets_and_starts():
    cfg = WorldConfig(
        width=10,
        height=10,
        agents=2,
        roi_size=3,
        base_size=3,
        formation="explicit",
        targets=[[9, 9], [7, 8]],
        starts=[[0, 0], [1, 2]],
        obstacle_density=0,
    )
    w = make_world(cfg)
    assert w.targets.tolist() == [[9, 9], [7, 8]] and w.starts.tolist() == [[0, 0], [1, 2]]


def test_save_load_roundtrip(tmp_path):
    w = make_world(WorldConfig(width=20, height=15, agents=4, roi_size=4, base_size=4, seed=5))
    w.save(tmp_path / "w.json")
    assert World.load(tmp_path / "w.json") == w
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"hello": 1}))
    with pytest.raises(ValueError, match="not a swarmq world"):
        World.load(bad)


def test_ascii_map_file_and_orientation(tmp_path):
    rows = ["..T", "#..", "A.."]
    p = tmp_path / "m.txt"
    p.write_text("\n".join(rows) + "\n")
    w = make_world(WorldConfig(obstacle_map=str(p), roi=[2, 2, 1, 1], base=[0, 0, 1, 1]))
    assert w.starts.tolist() == [[0, 0]] and w.targets.tolist() == [[2, 2]]
    assert w.obstacles[0, 1] and w.obstacles.sum() == 1  # row 1 from the top is y = 1
    assert w.to_ascii() == "\n".join(rows)
    obst, st, tg = parse_ascii(rows)
    assert st == [(0, 0)] and tg == [(2, 2)]


def test_lower_bound_hand_built():
    # A wall forces a detour: start (0,0) to target (2,0) around the obstacle column x=1 (y=0,1).
    w = make_world(
        WorldConfig(ascii_map=["...", ".#.", "A#T"], roi=[2, 0, 1, 1], base=[0, 0, 1, 1])
    )
    assert w.lower_bound() == 6
    assert bottleneck_assignment(np.array([[1, 10], [2, 3]]))[0] == 3
    assert bottleneck_assignment(np.array([[5, 1], [1, 5]]))[0] == 1


BAD = [
    (dict(width=1), "width"),
    (dict(height=0), "height"),
    (dict(agents=0), "agents"),
    (dict(formation="star"), "formation"),
    (dict(obstacle_density=1.0), "obstacle_density"),
    (dict(obstacle_density=-0.1), "obstacle_density"),
    (dict(roi=[45, 45, 8, 8]), "roi"),
    (dict(roi=[0, 0, 8, 8]), "roi"),  # overlaps the base
    (dict(base=[-1, 0, 8, 8]), "base"),
    (dict(agents=25), "formation"),  # a 5x5 box with spacing 2 needs 9 cells in an 8x8 ROI
    (
        dict(agents=17, spacing=1, start_spacing=1, base_size=4),
        "agents",
    ),  # more agents than start cells
    (dict(obstacle_density=0.95), "obstacle_density"),
    (
        dict(
            width=10,
            height=10,
            roi_size=3,
            base_size=3,
            agents=1,
            obstacle_density=0.5,
            max_tries=3,
        ),
        "max_tries",
    ),
    (dict(formation="explicit"), "targets"),
    (dict(targets=[[1, 2, 3]], formation="explicit"), "targets"),
]


@pytest.mark.parametrize("kw,field", BAD)
def test_bad_configs_name_the_field(kw, field):
    with pytest.raises(ValueError, match=f"^{field}"):
        make_world(WorldConfig(**kw))


def test_unreachable_target_in_explicit_map():
    with pytest.raises(ValueError, match="cannot be reached"):
        make_world(WorldConfig(ascii_map=["..#T", "A.#."], roi=[3, 0, 1, 2], base=[0, 0, 1, 2]))


def test_unknown_world_key():
    with pytest.raises(ValueError, match="world.colour"):
        WorldConfig.from_dict({"colour": 1})
