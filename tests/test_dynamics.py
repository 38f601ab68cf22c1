"""Every rule of one step on hand-built tiny worlds with scripted actions."""

import torch

from conftest import tiny_world
from swarmq_torch.sim import dynamics
from swarmq_torch.sim.dynamics import RewardScheme, build_tables, step, step_rewards, team_bonus
from swarmq_torch.sim.world import DOWN, LEFT, RIGHT, UP, WorldConfig, make_world

# x:   0123        y
W1 = [
    "..TT",  # 2
    ".#..",  # 1
    "A..A",
]  # 0
# starts: agent 0 at (0,0), agent 1 at (3,0); targets 0 at (2,2), 1 at (3,2); obstacle at (1,1)


def setup(rows=W1, roi=(2, 2, 2, 1), base=(0, 0, 1, 1), **kw):
    w = tiny_world(rows, roi=list(roi), base=list(base))
    tb = build_tables(w, **kw)
    K = w.n_agents
    pos = tb.starts.clone()
    return w, tb, pos, torch.zeros(1, K, dtype=torch.bool), torch.zeros(1, K, dtype=torch.bool)


def cell(w, x, y):
    return int(w.state(x, y))


def act(*a):
    return torch.tensor([list(a)])


def test_collision_off_grid_and_obstacle_stay_put_with_penalty():
    w, tb, pos, fin, taken = setup()
    out = step(tb, torch.zeros(1, dtype=torch.long), pos, act(DOWN, RIGHT), fin, taken)
    assert out.pos.tolist() == [[cell(w, 0, 0), cell(w, 3, 0)]]
    assert out.collided.tolist() == [[True, True]]
    assert step_rewards(dynamics.sql_rewards(), out).tolist() == [[-1.0, -1.0]]
    # Obstacle: agent 0 at (1,0) moving up into (1,1).
    pos = torch.tensor([[cell(w, 1, 0), cell(w, 3, 0)]])
    out = step(tb, torch.zeros(1, dtype=torch.long), pos, act(UP, UP), fin, taken)
    assert out.pos.tolist() == [[cell(w, 1, 0), cell(w, 3, 1)]]
    assert out.collided.tolist() == [[True, False]]
    assert step_rewards(dynamics.sql_rewards(), out).tolist() == [[-1.0, 0.0]]


def test_taking_a_target_stops_the_agent_and_rewards_it():
    w, tb, pos, fin, taken = setup()
    pos = torch.tensor([[cell(w, 2, 1), cell(w, 3, 0)]])
    out = step(tb, torch.zeros(1, dtype=torch.long), pos, act(UP, UP), fin, taken)
    assert out.took.tolist() == [[True, False]] and out.took_target.tolist() == [[0, -1]]
    assert out.finished.tolist() == [[True, False]] and out.taken.tolist() == [[True, False]]
    assert step_rewards(dynamics.sql_rewards(), out).tolist() == [[10.0, 0.0]]
    # A finished agent never moves again, whatever its action.
    out2 = step(
        tb, torch.zeros(1, dtype=torch.long), out.pos, act(LEFT, UP), out.finished, out.taken
    )
    assert out2.pos[0, 0] == cell(w, 2, 2) and not out2.active[0, 0] and not out2.collided[0, 0]


def test_two_claimants_same_step_and_walking_over_a_taken_target():
    rows = ["..T.T", ".....", "A...A"]  # targets 0 at (2,2), 1 at (4,2)
    w = tiny_world(rows, roi=[2, 2, 3, 1], base=[0, 0, 1, 1])
    tb = build_tables(w)
    m = torch.zeros(1, dtype=torch.long)
    z = torch.zeros(1, 2, dtype=torch.bool)
    pos = torch.tensor([[cell(w, 1, 2), cell(w, 3, 2)]])
    out = step(tb, m, pos, act(RIGHT, LEFT), z, z)  # both step onto (2,2) = target 0
    assert out.pos.tolist() == [[cell(w, 2, 2), cell(w, 2, 2)]]  # agents may share a cell
    assert out.took.tolist() == [[True, False]]
    assert out.finished.tolist() == [[True, False]]
    r = step_rewards(dynamics.sql_rewards(), out)
    assert r.tolist() == [[10.0, 0.0]]
    # Agent 1 walks over the taken target to the free one at (4,2).
    out = step(tb, m, out.pos, act(UP, RIGHT), out.finished, out.taken)
    out = step(tb, m, out.pos, act(UP, RIGHT), out.finished, out.taken)
    assert out.pos.tolist() == [[cell(w, 2, 2), cell(w, 4, 2)]]
    assert out.taken.tolist() == [[True, True]] and out.finished.tolist() == [[True, True]]


def test_roi_entry_reward_and_wall_border():
    w = tiny_world(["..TT", "....", "A..A"], roi=[2, 1, 2, 2], base=[0, 0, 1, 1])
    sub1 = dynamics.subtask1_rewards()
    for border in ("free", "wall"):
        tb = build_tables(w, roi_border=border)
        m = torch.zeros(1, dtype=torch.long)
        z = torch.zeros(1, 2, dtype=torch.bool)
        pos = torch.tensor([[cell(w, 1, 1), cell(w, 3, 0)]])
        out = step(tb, m, pos, act(RIGHT, UP), z, z)  # both enter the ROI
        assert out.entered_roi.tolist() == [[True, True]]
        assert step_rewards(sub1, out).tolist() == [[10.0, 10.0]]
        # Now agent 0 at (2,1) tries to leave left.
        out2 = step(tb, m, out.pos, act(LEFT, UP), out.finished, out.taken)
        if border == "wall":
            assert out2.pos[0, 0] == cell(w, 2, 1) and out2.collided[0, 0]
            assert step_rewards(sub1, out2)[0, 0] == -1.0
        else:
            assert out2.pos[0, 0] == cell(w, 1, 1) and not out2.collided[0, 0]


def test_agent_blocking_option():
    rows = ["..T.T", ".....", "A...A"]
    w = tiny_world(rows, roi=[2, 2, 3, 1], base=[0, 0, 1, 1])
    m = torch.zeros(1, dtype=torch.long)
    z = torch.zeros(1, 2, dtype=torch.bool)
    pos = torch.tensor([[cell(w, 1, 1), cell(w, 2, 1)]])
    # Agent 0 moves right into the cell agent 1 is leaving: agent 1 moves after agent 0, so 0 is blocked.
    free = step(build_tables(w), m, pos, act(RIGHT, UP), z, z)
    assert free.pos.tolist() == [[cell(w, 2, 1), cell(w, 2, 2)]]
    blk = step(build_tables(w, agent_blocking=True), m, pos, act(RIGHT, UP), z, z)
    assert blk.pos.tolist() == [[cell(w, 1, 1), cell(w, 2, 2)]]
    assert blk.collided.tolist() == [[True, False]]
    # Agent 0 leaves (2,1) before agent 1 (moving later in index order) steps into it.
    blk2 = step(
        build_tables(w, agent_blocking=True),
        m,
        torch.tensor([[cell(w, 2, 1), cell(w, 1, 1)]]),
        act(UP, RIGHT),
        z,
        z,
    )
    assert blk2.pos.tolist() == [[cell(w, 2, 2), cell(w, 2, 1)]]  # 0 left (2,1) before 1 moved in


def test_team_bonus_values():
    sch = RewardScheme()
    fin = torch.tensor([[True, False], [True, True]])
    succ = torch.tensor([False, True])
    assert team_bonus(sch, fin, succ).tolist() == [[-1.0, -2.0], [10.0, 10.0]]


def test_random_steps_invariants_two_worlds_one_finishes():
    w_easy = tiny_world(["T...", "....", "A..."], roi=[0, 2, 1, 1], base=[0, 0, 1, 1])
    w_hard = tiny_world(["...T", ".#..", "A..."], roi=[3, 2, 1, 1], base=[0, 0, 1, 1])
    tb = build_tables([w_easy, w_hard])
    m = torch.tensor([0, 1])
    pos = tb.starts[m].clone()
    fin = torch.zeros(2, 1, dtype=torch.bool)
    taken = torch.zeros(2, 1, dtype=torch.bool)
    # World 0 walks straight up to its target; world 1 keeps bumping into the bottom wall.
    for _ in range(3):
        a = torch.tensor([[UP], [DOWN]])
        out = step(tb, m, pos, a, fin, taken)
        pos, fin, taken = out.pos, out.finished, out.taken
    assert fin.tolist() == [[True], [False]] and taken.tolist() == [[True], [False]]
    assert pos[1, 0] == cell(w_hard, 0, 0)


def test_property_random_steps_many_seeds():
    for seed in range(5):
        w = make_world(
            WorldConfig(
                width=10,
                height=9,
                agents=4,
                roi_size=4,
                base_size=4,
                obstacle_density=0.15,
                seed=seed,
            )
        )
        tb = build_tables([w])
        g = torch.Generator().manual_seed(seed)
        B, K = 3, w.n_agents
        m = torch.zeros(B, dtype=torch.long)
        pos = tb.starts[m].clone()
        fin = torch.zeros(B, K, dtype=torch.bool)
        taken = torch.zeros(B, K, dtype=torch.bool)
        obst = torch.as_tensor(w.obstacles.reshape(-1))
        tcells = tb.targets[0]
        for _ in range(300):
            a = torch.randint(0, 4, (B, K), generator=g)
            out = step(tb, m, pos, a, fin, taken)
            assert not obst[out.pos].any()
            assert ((out.pos >= 0) & (out.pos < w.n_states)).all()
            assert (out.pos[fin] == pos[fin]).all()  # stopped agents never move
            # At most one finished agent per target, and a finished agent sits on a taken target.
            for b in range(B):
                on = out.pos[b][out.finished[b]]
                assert len(set(on.tolist())) == len(on)
                assert set(on.tolist()) <= set(tcells[out.taken[b]].tolist())
            assert out.finished.sum() == out.taken.sum()
            pos, fin, taken = out.pos, out.finished, out.taken
