"""The map families (seeded generators, disjoint splits, solvable maps), MovingAI maps, the BFS's two
forms, and the planner baseline (bound <= optimum <= planner)."""

from __future__ import annotations

import json
import subprocess
import sys
from collections import deque

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from swarmq_torch.config import ConfigError
from swarmq_torch.envs.planner import Planner
from swarmq_torch.envs.rollout import greedy_episodes
from swarmq_torch.runs.evaluation import evaluate_policy
from swarmq_torch.sim import bounds
from swarmq_torch.sim.dynamics import sql_rewards
from swarmq_torch.sim.families import (
    _SPLIT_RANGE,
    FAMILIES,
    SPLITS,
    family_map,
    family_maps,
    family_seed,
    parse_set,
)
from swarmq_torch.sim.maps import load_maps
from swarmq_torch.sim.optimum import exact_optimum
from swarmq_torch.sim.task import TaskConfig
from swarmq_torch.sim.world import (
    World,
    WorldConfig,
    bfs,
    make_world,
    parse_ascii,
    validate_world,
)


def test_split_seeds_are_disjoint_and_inside_their_ranges():
    for name in FAMILIES:
        seen = {}
        for split in SPLITS:
            seeds = {family_seed(name, split, i) for i in range(500)}
            lo, hi = _SPLIT_RANGE[split]
            assert len(seeds) == 500 and all(lo <= s < hi for s in seeds)
            seen[split] = seeds
        assert not seen["train"] & seen["heldout"] and not seen["validation"] & seen["heldout"]


@pytest.mark.parametrize("name", list(FAMILIES))
def test_every_family_draws_solvable_maps_the_same_every_time(name):
    ws = [family_map(name, "heldout", i) for i in range(2)]
    for i, w in enumerate(ws):
        validate_world(w)  # every start and target reachable
        assert w.lower_bound() > 0 and w.meta["family"] == name and w.meta["index"] == i
        assert w == family_map(name, "heldout", i)
        assert make_world(WorldConfig.from_dict(w.to_config())) == w  # what sql-sie retrains on
    assert ws[0] != family_map(name, "validation", 0)
    lay = FAMILIES[name].layout
    assert (ws[0].width, ws[0].height, ws[0].n_agents) == (lay.width, lay.height, lay.agents)


@pytest.mark.parametrize("p", [10, 20, 30])
def test_random_families_put_obstacles_anywhere_at_their_density(p):
    w = family_map(f"random-{p}", "train", 3)
    n = w.obstacles.sum()
    target = p / 100 * w.width * w.height
    assert target - 2 * w.n_agents <= n <= target  # only the start and target cells are cleared
    x0, y0, rw, rh = w.roi
    assert w.obstacles[x0 : x0 + rw, y0 : y0 + rh].any()  # the ROI is not cleared


def _areas_mask(w: World, margin: int) -> np.ndarray:
    m = np.zeros_like(w.obstacles)
    for x0, y0, rw, rh in (w.base, w.roi):
        m[max(0, x0 - margin) : x0 + rw + margin, max(0, y0 - margin) : y0 + rh + margin] = True
    return m


def test_maze_corridors_are_one_or_two_cells_wide():
    for i in range(4):
        w = family_map("maze", "heldout", i)
        free = ~w.obstacles
        near = _areas_mask(w, 2)
        for x in range(w.width - 2):
            for y in range(w.height - 2):
                if not near[x : x + 3, y : y + 3].any():
                    assert not free[x : x + 3, y : y + 3].all(), (i, x, y)


def test_rooms_have_walls_with_doors():
    w = family_map("rooms", "heldout", 0)
    for x in range(10, w.width, 10):
        col = w.obstacles[x, 10:40]  # away from the cleared base and ROI
        assert col.mean() > 0.7 and not col.all()


def test_named_sets_parse_and_bad_ones_name_the_field():
    assert parse_set("maze") == ("maze", "heldout") and parse_set("rooms:validation")
    assert parse_set("some/path") is None
    with pytest.raises(ConfigError, match="maps: 'maze:test'"):
        parse_set("maze:test")
    assert len(family_maps("warehouse", 3)) == 3
    assert len(TaskConfig().map_set("random-10:train", 2)) == 2


# --------------------------------------------------------------------------- MovingAI maps
MOVINGAI = """type octile
height 20
width 24
map
"""


def _movingai_rows(g) -> list[str]:
    return ["".join(g.choice(list(".@T"), p=[0.9, 0.05, 0.05]) for _ in range(24))
            for _ in range(20)]  # fmt: skip


def test_movingai_maps_read_as_our_ascii_reads_them(tmp_path):
    rows = _movingai_rows(np.random.default_rng(1))
    f = tmp_path / "den.map"
    f.write_text(MOVINGAI + "\n".join(rows) + "\n")
    (w,) = load_maps(f)
    ours, _, _ = parse_ascii([r.replace("@", "#").replace("T", "#") for r in rows])
    cleared = _areas_mask(w, 0)
    assert np.array_equal(w.obstacles, ours & ~cleared) and w.meta["format"] == "movingai"
    assert (w.width, w.height, w.n_agents) == (24, 20, 16)


@pytest.mark.parametrize("text,match", [
    ("type octile\nheight 3\nmap\n...\n", "needs 'height H', 'width W'"),
    ("type octile\nheight 2\nwidth 3\nmap\n...\n", "expected 2 rows of 3"),
    ("type octile\nheight 2\nwidth 3\nmap\n...\n.x.\n", "unknown letters"),
])  # fmt: skip
def test_bad_movingai_maps_are_refused_naming_the_file(tmp_path, text, match):
    f = tmp_path / "bad.map"
    f.write_text(text)
    with pytest.raises(ConfigError, match=f"maps: bad.map: .*{match}"):
        load_maps(f)


# --------------------------------------------------------------------------- BFS
def _deque_bfs(obst, src):
    W, H = obst.shape
    d = np.full((W, H), -1)
    if obst[src]:
        return d
    d[src] = 0
    q = deque([src])
    while q:
        x, y = q.popleft()
        for nx, ny in ((x, y + 1), (x, y - 1), (x - 1, y), (x + 1, y)):
            if 0 <= nx < W and 0 <= ny < H and not obst[nx, ny] and d[nx, ny] < 0:
                d[nx, ny] = d[x, y] + 1
                q.append((nx, ny))
    return d


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 12), st.integers(1, 12), st.floats(0, 0.6), st.integers(0, 2**31))
def test_both_bfs_forms_equal_a_plain_queue_bfs(W, H, density, seed):
    g = np.random.default_rng(seed)
    obst = g.random((W, H)) < density
    src = (int(g.integers(W)), int(g.integers(H)))
    assert np.array_equal(bfs(obst, src), _deque_bfs(obst, src))
    srcs = np.stack([g.integers(0, W, 3), g.integers(0, H, 3)], -1)[None]
    layered = bounds._bfs_layers(obst[None], srcs)
    kernel = bounds._compiled()
    if kernel is not None:
        assert np.array_equal(layered, kernel(obst[None].copy(), srcs))
    assert np.array_equal(layered, bounds.bfs_fields(obst[None], srcs, often=True))


# --------------------------------------------------------------------------- the planner
def _task(blocking=False, max_steps=200):
    t = TaskConfig(max_steps=max_steps, agent_blocking=blocking, obs="cell")
    return t.resolved(sql_rewards(), "free")


def _world(rows) -> World:
    from swarmq_torch.sim.maps import _world_from_rows

    return _world_from_rows(rows, "test")


SMALL_MAPS = [
    ["....T", ".#...", "A...."],
    [".T", ".T", "AA"],  # the bound is loose here: 2, the optimum 3
    ["T..#T", "..#..", "A...A"],
    ["..T..", ".###.", "A.T.A"],
]


@pytest.mark.parametrize("blocking", [False, True])
@pytest.mark.parametrize("rows", SMALL_MAPS)
def test_the_planner_brackets_the_optimum(rows, blocking):
    w = _world(rows)
    (row,) = greedy_episodes(Planner(), [w], _task(blocking))
    opt = exact_optimum(w, agent_blocking=blocking)
    assert row["success_rate"] == 1.0
    assert row["lower_bound"] <= opt <= row["team_steps"]


def test_the_planner_meets_the_bound_on_open_ground():
    from swarmq_torch.sim.world import WorldConfig, make_world

    w = make_world(WorldConfig(width=16, height=16, agents=4, obstacle_density=0.0))
    (row,) = greedy_episodes(Planner(), [w], _task())
    assert row["team_steps"] == w.lower_bound()


def test_the_planner_queues_through_doors_with_blocking():
    free = evaluate_policy("planner", "rooms", 3)
    queued = evaluate_policy("planner", "rooms", 3, agent_blocking=True)
    assert queued["success_rate"]["mean"] == 1.0 and queued["agent_blocking"]
    for a, b in zip(free["per_map"], queued["per_map"]):
        assert a["lower_bound"] <= a["team_steps"] <= b["team_steps"]


def test_evaluate_policy_reports_the_bound_beside_the_planner():
    rep = evaluate_policy("planner", "random-20", 3)
    assert rep["success_rate"]["n"] == 3 and len(rep["per_map"]) == 3
    for r in rep["per_map"]:
        assert r["lower_bound"] <= r["team_steps"] and r["success_rate"] == 1.0
    with pytest.raises(ConfigError, match="policy: .oracle. is no policy of the form task"):
        evaluate_policy("oracle", "paper")


def test_cli_evaluates_the_planner_without_a_run(tmp_path, capsys):
    out = tmp_path / "planner.json"
    cmd = [sys.executable, "-m", "swarmq_torch", "evaluate", "--policy", "planner",
           "--maps", "maze", "--n-maps", "2", "--out", str(out)]  # fmt: skip
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    rep = json.loads(out.read_text())
    assert rep["policy"] == "planner" and rep["maps"] == "maze" and len(rep["per_map"]) == 2
    # Bad requests end with one line naming the option (in-process: main() is what the CLI runs).
    from swarmq_torch.cli import main

    for extra, match in ((["--epsilon", "0.1"], "policy: --epsilon"),
                         (["--action-mask"], "--action-mask, --agent-networks"),
                         (["--agent-networks", "cycle"], "--give-way apply to trained runs"),
                         (["--loop-escape", "1"], "--loop-escape, --loop-window and"),
                         (["--loop-window", "8"], "--loop-window and --give-way apply"),
                         (["--give-way", "3"], "--give-way apply to trained runs"),
                         (["--run", str(tmp_path)], "run: give either")):  # fmt: skip
        assert main(cmd[3:] + extra) == 2
        assert match in capsys.readouterr().err


def test_a_target_behind_another_is_sealed_under_blocking(tmp_path):
    from swarmq_torch.sim.bounds import sealed_targets

    w = _world(["AATT", "####"])  # the far target is reached only over the near one
    assert sealed_targets(w.obstacles, w.starts, w.targets).tolist() == [False, True]
    assert exact_optimum(w, agent_blocking=True) is None  # no policy solves it with blocking
    assert exact_optimum(w) is not None  # without blocking an agent walks over a taken target
    (tmp_path / "m.txt").write_text("AATT\n####\n")
    rep = evaluate_policy("planner", str(tmp_path / "m.txt"), agent_blocking=True, max_steps=30)
    assert rep["unsolvable_under_blocking"] == [0] and rep["success_rate"]["mean"] == 0.0
    assert rep["success_rate_solvable"] is None  # no map left to score
    assert "unsolvable_under_blocking" not in evaluate_policy("planner", str(tmp_path / "m.txt"))


def test_the_planner_fails_under_blocking_only_where_no_policy_can_succeed():
    rep = evaluate_policy("planner", "random-20", 8, agent_blocking=True)
    failed = {r["map"] for r in rep["per_map"] if r["success_rate"] < 1}
    assert failed and failed <= set(rep["unsolvable_under_blocking"])
    n = 8 - len(rep["unsolvable_under_blocking"])
    assert rep["success_rate_solvable"] == {"mean": 1.0, "std": 0.0 if n > 1 else None, "n": n}


# --------------------------------------------------------------------------- training on families
def test_a_mixture_of_families_is_a_training_pool_of_their_training_maps():
    """Map i is map i // n of family i mod n's training split; starts=mixed spreads the agents of
    half of each family's maps anywhere (so no family is always started in the base)."""
    from swarmq_torch.sim.maps import MapDistribution, pool_seed, train_maps
    from swarmq_torch.sim.world import WorldConfig

    d = MapDistribution(families="maze, random-20", n_train=8)
    assert d.families == "maze,random-20"
    pool = train_maps(WorldConfig(), d)
    for i, w in enumerate(pool):
        name, j = ("maze", "random-20")[i % 2], i // 2
        ref = family_map(name, "train", j)
        assert w.seed == ref.seed == pool_seed(d, i)
        assert np.array_equal(w.obstacles, ref.obstacles)
        assert np.array_equal(w.targets, ref.targets)
        anywhere = w.meta.get("starts") == "anywhere"
        assert anywhere == (j % 2 == 1)  # the generator's rule for map j at anywhere_fraction 0.5
        if not anywhere:
            assert np.array_equal(w.starts, ref.starts)
    held = {family_seed(n, "heldout", i) for n in ("maze", "random-20") for i in range(100)}
    assert not held & {w.seed for w in pool}


@pytest.mark.parametrize(
    "d,match",
    [
        ({"maps": {"families": "large-16"}}, "100 x 100"),
        ({"kind": "move", "maps": {"families": "maze"}}, "kind=move"),
        ({"maps": {"families": "maze,nope"}}, "'nope' is no map family"),
    ],
)
def test_a_mixture_of_the_wrong_shape_or_task_is_refused_naming_the_field(d, match):
    with pytest.raises(ConfigError, match=match) as e:
        TaskConfig.from_dict(d)
    assert e.value.field == "task.maps.families"


def test_a_run_written_before_families_existed_reads_back():
    from swarmq_torch.learn.deep.config import DQNConfig
    from swarmq_torch.learn.deep.trainer import same_start_file, start_files

    cfg = DQNConfig.from_dict({"task": {"maps": {"n_train": 4}}, "eval_maps": 1})
    text = start_files(cfg)["maps.json"]
    old = json.loads(text)
    del old["distribution"]["families"]
    assert same_start_file("maps.json", json.dumps(old), text)
    old["distribution"]["families"] = "maze"
    assert not same_start_file("maps.json", json.dumps(old), text)
    mixed = DQNConfig.from_dict({"task": {"maps": {"n_train": 4, "families": "maze,rooms"}}})
    seeds = json.loads(start_files(mixed)["maps.json"])["train_seeds"]
    assert seeds == [w.seed for w in mixed.task.train_pool()]


@pytest.mark.parametrize("policy", ["target-path", "assigned-path", "walled-path", "planner-path"])
def test_the_target_path_follower_solves_mazes_within_the_bound_bracket(policy):
    """``--policy target-path`` / ``assigned-path`` / ``walled-path`` (each agent along its target path) is a
    feasible policy: it solves these maps, never below the lower bound, and refuses an env without
    the feature."""
    rep = evaluate_policy(policy, "maze:validation", 2)
    assert rep["success_rate"]["mean"] == 1.0
    for r in rep["per_map"]:
        assert r["team_steps"] >= r["lower_bound"]
    from swarmq_torch.envs.formation import FormationEnv
    from swarmq_torch.envs.planner import PathFollower

    with pytest.raises(ValueError, match="target_path"):
        PathFollower().bind(FormationEnv(family_map("maze", "validation", 0)))


@pytest.mark.parametrize("policy", ["planner", "walled-path"])
def test_a_policy_without_a_network_does_not_depend_on_the_observation(policy):
    """``evaluate --policy`` builds its env with the small ``coords`` observation (``POLICY_OBS``),
    not the one-hot cell: the policies read the state only, so every row is the same."""
    import dataclasses

    from swarmq_torch.envs.planner import POLICIES
    from swarmq_torch.runs.evaluation import POLICY_OBS

    assert POLICY_OBS == "coords"
    worlds = [family_map("rooms", "validation", i) for i in range(2)]
    task = _task(True, 400)
    task = dataclasses.replace(task, **POLICIES[policy].task)
    rows = {o: greedy_episodes(POLICIES[policy](), worlds, dataclasses.replace(task, obs=o))
            for o in ("cell", "coords", "local")}  # fmt: skip
    assert rows["cell"] == rows["coords"] == rows["local"]
    assert evaluate_policy(policy, "rooms:validation", 2, agent_blocking=True,
                           max_steps=400)["per_map"][0]["team_steps"] == rows["cell"][0]["team_steps"]  # fmt: skip


def test_sql_sie_retrained_on_each_map_learns_there_and_reports_its_seconds(tmp_path):
    """``--policy sql-sie``: SQL-SIE trained on the map itself (1 trial) before its greedy
    episode; more episodes reach the bound, every map reports its training seconds, and the
    option is refused where it does not apply."""
    (tmp_path / "m.txt").write_text("......T\n..#..T.\nA.#....\nA......\n")
    maps = str(tmp_path / "m.txt")
    short, long = (evaluate_policy("sql-sie", maps, retrain={"episodes": e, "seed": 3},
                                   max_steps=60) for e in (1, 300))  # fmt: skip
    row = long["per_map"][0]
    assert row["team_steps"] == row["lower_bound"] == 8.0 and row["success_rate"] == 1.0
    assert short["per_map"][0]["team_steps"] > 8.0 and row["train_s"] > 0
    assert long["retrain"] == {"method": "sql-sie", "episodes": 300, "seed": 3}
    assert long["train_s"]["n"] == 1
    for kw, match in (({"policy": "planner", "retrain": {"episodes": 5}}, "retrain: applies to"),
                      ({"policy": "sql-sie", "retrain": {"episodes": 0}}, "retrain.episodes"),
                      ({"policy": "sql-sie", "retrain": {"epsiodes": 5}}, "retrain: unknown field"),
                      ({"policy": "sql-sie", "retrain": {}, "task": "move"}, "retrain")):  # fmt: skip
        with pytest.raises(ConfigError, match=match):
            evaluate_policy(maps=maps, max_steps=60, **kw)
    from swarmq_torch.cli import main

    out = tmp_path / "sie.json"
    assert main(["evaluate", "--policy", "sql-sie", "--maps", maps, "--retrain-episodes", "20",
                 "--seed", "1", "--out", str(out)]) == 0  # fmt: skip
    assert json.loads(out.read_text())["retrain"] == {
        "method": "sql-sie",
        "episodes": 20,
        "seed": 1,
    }


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 5), st.integers(1, 6), st.integers(1, 30), st.integers(1, 7),
       st.integers(0, 2**31 - 1))  # fmt: skip
def test_the_flat_gather_is_the_three_index_gather(M, J, K, N, seed):
    """``gather3``: ``D[i, j, k]`` on broadcast index tensors, the same values and shape, on
    contiguous fields and (by the fallback) on a transposed view."""
    import torch

    gather3 = bounds.gather3
    g = torch.Generator().manual_seed(seed)
    D = torch.randint(0, 1000, (M, J, K), generator=g, dtype=torch.int32)
    i = torch.randint(0, M, (N, 1, 1), generator=g)
    j = torch.randint(0, J, (1, 3, 1), generator=g)
    k = torch.randint(0, K, (N, 1, 2), generator=g)
    assert torch.equal(gather3(D, i, j, k), D[i, j, k])
    T = D.transpose(1, 2)  # [M, K, J], not contiguous
    assert torch.equal(gather3(T, i, k.clamp(max=K - 1), j), T[i, k, j])
