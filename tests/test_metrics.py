import pytest
import torch

from swarmq_torch.sim.metrics import area_under_curve, mean_std, per_trial, welch_t
from swarmq_torch.sim.task import TaskConfig


def test_welch_t_known_values():
    pytest.importorskip("scipy")
    a = [1.0, 2.0, 3.0, 4.0, 5.0]
    b = [2.0, 4.0, 6.0, 8.0, 10.0]
    r = welch_t(a, b)
    # t = (3 - 6) / sqrt(2.5/5 + 10/5) = -3 / sqrt(2.5) ; df = 2.5^2 / (0.5^2/4 + 2^2/4) = 5.882...
    assert r["t"] == pytest.approx(-1.8973665961, rel=1e-9)
    assert r["df"] == pytest.approx(5.8823529412, rel=1e-9)
    assert r["p"] == pytest.approx(0.107531, abs=1e-5)  # checked by integrating the t density


def test_mean_std_and_per_trial():
    assert mean_std([1.0, 3.0]) == {"mean": 2.0, "std": pytest.approx(2**0.5), "n": 2}
    assert mean_std([4.0])["std"] is None
    x = torch.tensor([[1, 2, 3, 4], [5, 6, 7, 8], [0, 0, 0, 4], [0, 0, 0, 8]])
    # 2 trials of 2 worlds each; window from episode 2
    assert per_trial(x, 2, 2).tolist() == [5.5, 3.0]


def test_area_under_curve():
    assert area_under_curve([0.0, 1.0, 2.0]) == 2.0


def test_team_steps_counts_unfinished_agents_as_the_step_limit():
    from swarmq_torch.learn.tabular import backends
    from swarmq_torch.learn.tabular.build import make_context, trial_worlds
    from swarmq_torch.learn.tabular.config import TrainConfig
    from swarmq_torch.learn.tabular.state import new_state
    from swarmq_torch.sim.dynamics import build_tables
    from swarmq_torch.sim.world import UP, WorldConfig

    # agent 0 reaches its target in 2 steps, agent 1 walks into the wall for the whole episode
    cfg = TrainConfig(
        method="sql",
        trials=1,
        episodes=1,
        eps0=0,
        eps_min=0,
        task=TaskConfig(
            max_steps=7,
            world=WorldConfig(
                ascii_map=["T..", "...", "A.A", "..T"],
                roi=[0, 3, 1, 1],
                base=[0, 1, 1, 1],
                obstacle_density=0,
            ),
        ),
    )
    w = trial_worlds(cfg)[0]
    tb = build_tables(w)
    ctx = make_context(cfg, tb)
    q = torch.zeros(1, 2, tb.n_states, 4)
    q[0, :, :, UP] = (
        1.0  # both go up: agent 0 from (0,1) reaches (0,3); agent 1 from (2,1) stops at the wall
    )
    st = new_state(ctx, 1, q, torch.zeros(1, 1, 1, 4), [0], [0], "cpu")
    backends.advance(ctx, st, "torch", 10)
    assert st.out_team[0, 0] == 7 and st.out_first[0, 0] == 2 and st.out_on_targets[0, 0] == 1
