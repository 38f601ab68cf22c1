import json

import pytest
import torch

from conftest import SMALL, tabular
from swarmq_torch.io import load_checkpoint
from swarmq_torch.learn.tabular.config import TrainConfig
from swarmq_torch.runs.checkpoint import CHECKPOINT_FORMAT
from swarmq_torch.runs.lifecycle import train
from swarmq_torch.runs.results import load_run, save_run
from swarmq_torch.sim.task import TaskConfig
from swarmq_torch.sim.world import WorldConfig


def small(**kw):
    base = dict(
        trials=3,
        episodes=600,
        max_steps=200,
        eps_decay=0.01,
        floor_episode=400,
        roi_episodes=300,
        roi_eps_decay=0.02,
        world=WorldConfig(**SMALL),
    )
    base.update(kw)
    return tabular(**base)


@pytest.mark.parametrize("method", ["sql-sie", "sql-d", "sql"])
def test_learning_on_a_small_grid(method):
    r = train(small(method=method))
    s = r.summary()
    lb = s["lower_bound"]["mean"]
    assert lb == 18
    assert s["success_after"]["mean"] > 0.95
    if method == "sql-sie":
        assert s["greedy_team_steps"]["mean"] <= 1.25 * lb
    # learning happened: late episodes are far shorter than the first ones
    ts = r.metrics["team_steps"].double()
    assert ts[:, -100:].mean() < 0.5 * ts[:, :20].mean()


def test_same_seed_twice_is_identical_and_seed_matters():
    a = train(small(method="sql-sie", episodes=150))
    b = train(small(method="sql-sie", episodes=150))
    c = train(small(method="sql-sie", episodes=150, seed=1))
    assert torch.equal(a.q1, b.q1) and all(
        torch.equal(a.metrics[k], b.metrics[k]) for k in a.metrics
    )
    assert not torch.equal(a.q1, c.q1)


def test_a_trial_does_not_depend_on_its_batch():
    a = train(small(method="sql", episodes=80, trials=3))
    b = train(small(method="sql", episodes=80, trials=1))
    assert torch.equal(a.metrics["team_steps"][:1], b.metrics["team_steps"]) and torch.equal(
        a.q1[:1], b.q1
    )


@pytest.mark.parametrize("method", ["sql-sie", "sql-sae"])
def test_resume_equals_uninterrupted(tmp_path, method):
    cfg = small(method=method, episodes=120, checkpoint_every=25, sae_worlds=2)
    full = train(cfg)
    part = train(cfg, out=tmp_path, stop_after=50)
    assert int(part.metrics["team_steps"].shape[1]) < 120
    ck = load_checkpoint(tmp_path / "checkpoint.pt", (CHECKPOINT_FORMAT,))
    assert 50 <= int(ck["payload"]["state"]["ep"].min()) < 120
    res = train(cfg, out=tmp_path, resume=True)
    assert torch.equal(full.q1, res.q1)
    for k in full.metrics:
        assert torch.equal(full.metrics[k], res.metrics[k]), k
    if full.qroi is not None:
        assert torch.equal(full.qroi, res.qroi)


def test_resume_rejects_a_changed_config(tmp_path):
    cfg = small(method="sql", episodes=60, checkpoint_every=20)
    train(cfg, out=tmp_path, stop_after=20)
    with pytest.raises(ValueError, match="alpha"):
        train(
            small(method="sql", episodes=60, checkpoint_every=20, alpha=0.2),
            out=tmp_path,
            resume=True,
        )


def test_run_folder_roundtrip(tmp_path):
    r = train(small(method="sql-d", episodes=60), out=tmp_path)
    s = save_run(r, tmp_path)
    back = load_run(tmp_path)
    assert torch.equal(back.q1, r.q1) and torch.equal(
        back.metrics["team_steps"], r.metrics["team_steps"]
    )
    d = json.loads((tmp_path / "summary.json").read_text())
    for key in (
        "method",
        "agents",
        "trials",
        "episodes",
        "wall_seconds",
        "agent_steps",
        "team_steps_after",
        "gap_after",
        "success_after",
        "greedy_team_steps",
        "lower_bound",
    ):
        assert key in d
    assert d == json.loads(json.dumps(s))
    lines = (tmp_path / "episodes.csv").read_text().splitlines()
    assert len(lines) == 1 + 3 * 60 and lines[0].startswith("trial,world,episode,team_steps")


def test_checkpoint_loading_rejects_foreign_files(tmp_path):
    p = tmp_path / "x.pt"
    torch.save({"a": torch.zeros(1)}, p)
    with pytest.raises(ValueError, match="not a swarmq checkpoint"):
        load_checkpoint(p, (CHECKPOINT_FORMAT,))
    p.write_bytes(b"not a pickle at all")
    with pytest.raises(ValueError, match="not a swarmq checkpoint"):
        load_checkpoint(p, (CHECKPOINT_FORMAT,))

    class Evil:
        def __reduce__(self):
            return (print, ("pwned",))

    torch.save({"format": "swarmq-checkpoint-v1", "evil": Evil()}, p)
    with pytest.raises(ValueError, match="not a swarmq checkpoint"):
        load_checkpoint(p, (CHECKPOINT_FORMAT,))  # weights_only refuses the pickled call


@pytest.mark.parametrize(
    "kw,field",
    [
        (dict(method="dqn"), "method"),
        (dict(episodes=0), "episodes"),
        (dict(alpha=0.0), "alpha"),
        (dict(alpha=1.5), "alpha"),
        (dict(gamma=1.1), "gamma"),
        (dict(eps_min=-1), "eps_min"),
        (dict(tie_break="last"), "tie_break"),
        (dict(backend="jax"), "backend"),
        (dict(device="tpu"), "device"),
        (dict(roi_border="soft"), "task.roi_border"),
        (dict(rewards={"colision": -1}), "task.rewards.colision"),
        (dict(sae_strategy="vote"), "sae_strategy"),
    ],
)
def test_bad_train_configs_name_the_field(kw, field):
    with pytest.raises(ValueError, match=f"^{field}"):
        tabular(**kw)


def test_unknown_config_key():
    with pytest.raises(ValueError, match="^learning_rate: unknown key"):
        TrainConfig.from_dict({"learning_rate": 0.1})


def test_agents_that_do_not_fit():
    with pytest.raises(ValueError, match="formation"):
        train(TrainConfig(episodes=1, trials=1, task=TaskConfig(world=WorldConfig(agents=36))))


def test_the_seam_a_table_is_a_linear_network_on_the_cell_observation():
    """The interface at which a table and a network are interchangeable: a Q-table's values at the
    agents' cells are a linear network's (no bias, the table as its weights) on the env's ``cell``
    observation (one-hot), ``[B, K, A]`` both; and SIE's share is one ``amax`` over the agent dim for
    both families (Eq. 6 leaves zeros out)."""
    from swarmq_torch.learn.deep.networks import all_networks_on, value_network
    from swarmq_torch.learn.seam import agent_max, table_values
    from swarmq_torch.learn.tabular.rules import share_within

    g = torch.Generator().manual_seed(0)
    B, K, S, A = 2, 3, 7, 4
    q = torch.randn(B, K, S, A, generator=g)
    cell = torch.randint(0, S, (B, K), generator=g)
    obs = torch.nn.functional.one_hot(cell, S).float()  # the env's "cell" observation
    torch.testing.assert_close(table_values(q, cell), torch.einsum("bks,bksa->bka", obs, q))
    # Eq. 6 is the agent max of the table (zeros left out); deep SIE takes the same max of the
    # networks' values on one observation.
    q[0, 1, 2] = 0.0
    assert torch.equal(share_within(q)[:, 0], agent_max(q, 1, nonzero=True)[:, 0])
    net = value_network(S, K, False, 8, 1)
    v = all_networks_on(net, obs[0], K)  # [K(observations), K(networks), A]
    assert torch.equal(agent_max(v, 1)[:, 0], v.amax(1))


def test_torchrl_dqn_loss_reproduces_the_tabular_update():
    from tensordict import TensorDict
    from tensordict.nn import TensorDictModule
    from torchrl.data import Categorical
    from torchrl.modules import QValueActor
    from torchrl.objectives import DQNLoss

    from swarmq_torch.learn.tabular.rules import q_update

    torch.manual_seed(0)
    S, A, N = 6, 4, 5
    init = torch.randn(S, A)
    s = torch.tensor([0, 1, 2, 3, 4])
    a = torch.tensor([1, 0, 3, 2, 1])  # distinct (s, a) pairs
    r = torch.tensor([1.0, -1.0, 0.0, 10.0, 2.0])
    s2 = torch.tensor([5, 5, 0, 1, 5])
    term = torch.tensor([False, True, False, False, True])
    alpha, gamma = 0.1, 0.9

    class Table(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.q = torch.nn.Parameter(init.clone())

        def forward(self, cell):
            return self.q[cell]

    table = Table()
    actor = QValueActor(
        TensorDictModule(table, in_keys=["cell"], out_keys=["action_value"]),
        in_keys=["cell"],
        spec=Categorical(A),
    )
    loss = DQNLoss(actor, delay_value=False, loss_function="l2", action_space="categorical")
    loss.make_value_estimator(gamma=gamma)
    td = TensorDict(
        {
            "cell": s,
            "action": a,
            "next": {
                "cell": s2,
                "reward": r[:, None],
                "done": term[:, None],
                "terminated": term[:, None],
            },
        },
        batch_size=[N],
    )
    opt = torch.optim.SGD(
        table.parameters(), lr=alpha * N / 2
    )  # d/dq mean((q - y)^2) = 2 (q - y) / N
    opt.zero_grad()
    loss(td)["loss"].backward()
    opt.step()
    # Tabular: each transition on its own copy of the table, then read back the updated entries.
    Q = init.expand(1, N, S, A).clone()
    Q2 = q_update(Q, s[None], a[None], r[None], s2[None], term[None], alpha, gamma)
    expected = Q2[0, torch.arange(N), s, a]
    assert torch.allclose(table.q.detach()[s, a], expected, atol=1e-6)


@pytest.mark.slow
def test_paper_scale_sql_sie_learns():
    r = train(TrainConfig(method="sql-sie", trials=3, episodes=4000))
    s = r.summary()
    assert s["team_steps_after"]["mean"] < 130 and s["success_after"]["mean"] > 0.99
    assert s["greedy_team_steps"]["mean"] < 1.25 * s["lower_bound"]["mean"]


@pytest.mark.slow
@pytest.mark.parametrize("method", ["sql", "sql-sie"])
def test_paper_scale_backends_agree(method):
    pytest.importorskip("numba")
    kw = dict(method=method, trials=2, episodes=30, roi_episodes=200)
    a = train(TrainConfig(backend="torch", **kw))
    b = train(TrainConfig(backend="numba", **kw))
    assert torch.equal(a.q1, b.q1) and all(
        torch.equal(a.metrics[k], b.metrics[k]) for k in a.metrics
    )
