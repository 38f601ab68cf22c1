import pytest
import torch
from torchrl.collectors import Collector
from torchrl.envs import RewardSum, StepCounter, TransformedEnv
from torchrl.envs.utils import check_env_specs

from conftest import SMALL, tiny_world
from swarmq_torch.envs.formation import FormationEnv
from swarmq_torch.sim import dynamics
from swarmq_torch.sim.task import TaskConfig
from swarmq_torch.sim.world import RIGHT, UP, WorldConfig, make_world


def small_env(B=3, **kw):
    return FormationEnv(WorldConfig(**SMALL), batch_size=B, max_steps=25, **kw)


@pytest.mark.parametrize("B", [1, 4])
@pytest.mark.parametrize("bwad", [True, False, "both"])
def test_check_env_specs(B, bwad):
    check_env_specs(small_env(B), break_when_any_done=bwad)


def test_spec_shapes():
    env = small_env(2)
    K = 4
    assert env.action_spec["agents", "action"].shape == (2, K)
    assert env.observation_spec["agents", "terminated"].shape == (2, K, 1)
    assert env.full_done_spec["terminated"].shape == (2, 1)
    assert env.done_keys == ["done", "terminated", "truncated"] and env.reset_keys == ["_reset"]
    assert env.full_reward_spec["agents", "reward"].shape == (2, K, 1)
    assert env.observation_spec["agents", "coords"].shape == (2, K, 2)


def test_collector_with_random_policy_and_transforms():
    env = TransformedEnv(small_env(2), StepCounter())
    env.append_transform(
        RewardSum(in_keys=[("agents", "reward")], out_keys=[("agents", "episode_reward")])
    )
    check_env_specs(env)
    col = Collector(env, policy=None, frames_per_batch=100, total_frames=200)
    n = 0
    for td in col:
        # [*batch, K, 1]: the collector's batch dims, then the agents.
        assert td["next", "agents", "reward"].shape == (*td.batch_size, 4, 1)
        assert ("next", "agents", "episode_reward") in td.keys(True)
        n += 1
    assert n == 2


def test_env_matches_pure_core():
    w = make_world(WorldConfig(**SMALL))
    env = FormationEnv(w, batch_size=2, max_steps=40)
    tb = dynamics.build_tables(w)
    g = torch.Generator().manual_seed(0)
    td = env.reset()
    pos = tb.starts[[0, 0]].clone()
    fin = torch.zeros(2, 4, dtype=torch.bool)
    taken = torch.zeros(2, 4, dtype=torch.bool)
    running = torch.ones(2, dtype=torch.bool)
    steps = torch.zeros(2, dtype=torch.long)
    sch = dynamics.sql_rewards()
    for _ in range(40):
        a = torch.randint(0, 4, (2, 4), generator=g)
        td["agents", "action"] = a
        td = env.step(td)
        out = dynamics.step(tb, torch.zeros(2, dtype=torch.long), pos, a, fin, taken, running)
        r = dynamics.step_rewards(sch, out)
        assert torch.equal(td["next", "agents", "cell"], out.pos)
        assert torch.equal(td["next", "agents", "reward"].squeeze(-1), r)
        assert torch.equal(td["next", "agents", "terminated"].squeeze(-1), out.finished)
        pos, fin, taken = out.pos, out.finished, out.taken
        steps += running.long()
        running = running & ~(taken.all(1) | (steps >= 40))
        td = td["next"]
    assert td["truncated"].all() | td["terminated"].all()


def test_scripted_episode_terminates_with_team_bonus():
    w = tiny_world(["..TT", "....", "A..A"], roi=[2, 2, 2, 1], base=[0, 0, 1, 1])
    env = FormationEnv(w, batch_size=1, max_steps=10)
    td = env.reset()
    script = [(RIGHT, UP), (RIGHT, UP), (UP, UP), (UP, UP)]
    rewards = []
    for a in script:
        td["agents", "action"] = torch.tensor([list(a)])
        td = env.step(td)
        rewards.append(td["next", "agents", "reward"].squeeze(-1)[0].tolist())
        nxt = td["next"]
        if nxt["done"].all():
            break
        td = nxt
    # agent 1 (3,0) goes up twice to (3,2): takes target 1 at step 2; agent 0 (0,0) -> (2,0) -> (2,2) at step 4
    assert rewards == [[0.0, 0.0], [0.0, 10.0], [0.0, 0.0], [10.0, 0.0]]
    assert bool(nxt["terminated"].all()) and not bool(nxt["truncated"].any())
    assert nxt["agents", "team_bonus"].squeeze(-1).tolist() == [[10.0, 10.0]]


def test_step_limit_truncates_not_terminates():
    env = small_env(1)
    td = env.reset()
    for _ in range(25):
        td["agents", "action"] = torch.zeros(
            1, 4, dtype=torch.long
        )  # everyone bumps the top? no: up
        td = env.step(td)["next"]
    assert bool(td["truncated"].all()) and not bool(td["terminated"].any())
    assert td["agents", "truncated"].all()
    assert td["agents", "team_bonus"].squeeze(-1).tolist() == [[-2.0] * 4]


def test_partial_reset_only_masked_worlds():
    env = small_env(2)
    td = env.reset()
    td["agents", "action"] = torch.full((2, 4), UP)
    td = env.step(td)["next"]
    moved = td["agents", "cell"].clone()
    r = env.reset(td.set("_reset", torch.tensor([[True], [False]])))
    assert torch.equal(r["agents", "cell"][0], env.tables.starts[0])
    assert torch.equal(r["agents", "cell"][1], moved[1])


def test_an_agent_reset_flag_resets_its_whole_world_only():
    """("agents", "_reset") ``[B, K, 1]``: a flag on any agent resets that agent's world (worlds reset
    whole), and only it."""
    env = small_env(2)
    td = env.reset()
    td["agents", "action"] = torch.full((2, 4), UP)
    td = env.step(td)["next"]
    moved = td["agents", "cell"].clone()
    flags = torch.zeros(2, 4, 1, dtype=torch.bool)
    flags[1, 2] = True
    td.set(("agents", "_reset"), flags)
    r = env.reset(td)
    assert torch.equal(r["agents", "cell"][1], env.tables.starts[0])
    assert torch.equal(r["agents", "cell"][0], moved[0])
    assert env.steps.tolist() == [1, 0]


@pytest.mark.parametrize(
    "action,msg",
    [
        (torch.zeros(2, 4, 2, dtype=torch.long), "shape"),
        (torch.zeros(2, 4), "integer"),
        (torch.full((2, 4), 4), "allowed values"),
        (torch.full((2, 4), -1), "allowed values"),
    ],
)
def test_invalid_actions(action, msg):
    env = small_env(2)
    td = env.reset()
    td["agents", "action"] = action
    with pytest.raises(ValueError, match=msg):
        env.step(td)


def test_same_seed_same_trajectory():
    def run(seed):
        env = small_env(2)
        env.set_seed(seed)
        return env.rollout(30, break_when_any_done=False)["next", "agents", "cell"]

    assert torch.equal(run(3), run(3))
    assert not torch.equal(run(3), run(4))


def test_render_ascii_and_rgb():
    env = small_env(1)
    env.reset()
    txt = env.render("ansi")
    assert len(txt.splitlines()) == 12 and "0" in txt
    pytest.importorskip("matplotlib")
    img = env.render("rgb", trajectories=True)
    assert img.ndim == 3 and img.shape[2] == 3 and img.dtype.name == "uint8"
    with pytest.raises(ValueError, match="mode"):
        env.render("svg")


def test_an_agent_finishing_early_does_not_reset_its_world_in_a_rollout():
    # Agent 1 takes the target above it at step 1; agent 0 keeps walking; the world resets only on the root done.
    w = tiny_world(["....T", "A...T", "....A"], roi=[4, 1, 1, 2], base=[0, 0, 1, 2])
    env = FormationEnv(w, batch_size=1, max_steps=6)

    def policy(td):
        td["agents", "action"] = torch.tensor([[RIGHT, UP]])
        return td

    r = env.rollout(10, policy=policy, break_when_any_done=False)
    cells = r["next", "agents", "cell"][0]  # [T, K]
    a_term = r["next", "agents", "terminated"][0, :, :, 0]
    root_done = r["next", "done"][0, :, 0]
    assert a_term[0].tolist() == [False, True] and not root_done[0]
    # Agent 0 goes on moving right while agent 1 stays on its target, until truncation at step 6.
    assert cells[:4, 0].tolist() == [w.state(1, 1), w.state(2, 1), w.state(3, 1), w.state(4, 1)]
    assert (cells[:6, 1] == w.state(4, 1)).all()
    assert root_done[:6].tolist() == [False] * 5 + [True]
    assert r["next", "truncated"][0, 5, 0] and not r["next", "terminated"][0, 5, 0]


@pytest.mark.parametrize("method", ["sql", "sql-d"])
def test_the_env_and_the_training_loop_share_the_episode_layer(method):
    """Replaying the training loop's own actions in FormationEnv gives the same cells and step rewards,
    ends episodes at the same steps, and pays the team bonus that training applies."""
    from conftest import SMALL
    from swarmq_torch.learn.tabular.build import (
        env_for,
        fresh_state,
        make_context,
        tables_for,
        trial_worlds,
    )
    from swarmq_torch.learn.tabular.config import TrainConfig
    from swarmq_torch.learn.tabular.roi import pretrain_roi
    from swarmq_torch.learn.tabular.torch_ref import step_once
    from swarmq_torch.sim.world import WorldConfig

    cfg = TrainConfig(method=method, trials=2, episodes=3, eps_decay=0.3, map_per_trial=True, task=TaskConfig(max_steps=40, world=WorldConfig(**SMALL), rewards={'bonus': 'td'}))  # fmt: skip
    worlds = trial_worlds(cfg)
    ctx = make_context(cfg, tables_for(cfg, worlds, "cpu"))
    qroi = pretrain_roi(cfg, worlds).qroi if cfg.spec.decompose else torch.zeros(2, 1, 1, 4)
    st = fresh_state(cfg, ctx, qroi, "cpu")
    env = env_for(cfg.replace({"task.obs": "cell"}))
    td = env.reset()
    ends = 0
    while int(st.ep.min()) < cfg.episodes and int(st.ep.max()) < cfg.episodes:
        rec: list = []
        ep_before, ret_before = st.ep.clone(), st.ret.clone()
        step_once(ctx, st, record=rec)
        tr = rec[0]
        td["agents", "action"] = tr.action
        td = env.step(td)
        nxt = td["next"]
        assert torch.equal(nxt["agents", "cell"], tr.next_cell)
        assert torch.equal(nxt["agents", "reward"].squeeze(-1), tr.reward)
        ended = st.ep > ep_before
        assert torch.equal(nxt["done"].squeeze(-1), ended)
        if bool(ended.any()):
            ends += int(ended.sum())
            b = ended.nonzero()[0, 0]
            e = int(ep_before[b])
            bonus = st.out_return[b, e] - ret_before[b] - tr.reward[b]
            assert torch.allclose(nxt["agents", "team_bonus"][b].squeeze(-1), bonus)
        td = env.reset(nxt.set("_reset", nxt["done"])) if bool(nxt["done"].any()) else nxt
    assert ends >= 2
