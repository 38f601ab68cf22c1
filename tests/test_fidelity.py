"""The fidelity options (issue 12), rule by rule on tiny worlds, the metric readings, the objective, the
presets and a small run of the whole study. Backend equality of every option: test_backends.py."""

import math

import pytest
import torch

from conftest import SMALL, tabular
from swarmq_torch import TrainConfig, WorldConfig, train
from swarmq_torch.config import ConfigError
from swarmq_torch.learn.tabular import torch_ref
from swarmq_torch.learn.tabular.build import fresh_state, make_context, tables_for, trial_worlds
from swarmq_torch.learn.tabular.rules import initial_table
from swarmq_torch.learn.tabular.state import RunState
from swarmq_torch.sim import dynamics
from swarmq_torch.sim.metrics import read_episodes
from swarmq_torch.sim.task import TaskConfig


def tiny(**kw) -> TrainConfig:
    base = dict(trials=2, episodes=30, max_steps=80, roi_episodes=30, world=WorldConfig(**SMALL))
    return tabular(**{**base, **kw})


# --------------------------------------------------------------------------- initial tables
@pytest.mark.parametrize("dist,lo,hi", [("uniform", 0.5, 0.75), ("symmetric", 0.25, 0.75)])
def test_initial_noise_lies_in_its_interval_and_is_drawn_per_world(dist, lo, hi):
    q = initial_table((3, 2, 50, 4), 0.5, 0.25, dist, seed=7)
    assert q.dtype == torch.float32 and q.shape == (3, 2, 50, 4)
    assert float(q.min()) >= lo and float(q.max()) < hi
    assert not torch.equal(q[0], q[1]) and not torch.equal(q[0, 0], q[0, 1])
    assert torch.equal(q, initial_table((3, 2, 50, 4), 0.5, 0.25, dist, seed=7))
    assert not torch.equal(q, initial_table((3, 2, 50, 4), 0.5, 0.25, dist, seed=8))
    # A world's draws do not depend on the batch it is in.
    assert torch.equal(q[2], initial_table((1, 2, 50, 4), 0.5, 0.25, dist, 7, world_ids=[2])[0])
    u = (q - (0.5 if dist == "uniform" else 0.5)) / 0.25
    assert abs(float(u.mean()) - (0.5 if dist == "uniform" else 0.0)) < 0.05


def test_no_noise_is_the_constant_table():
    assert torch.equal(initial_table((2, 3, 4), 1.5), torch.full((2, 3, 4), 1.5))


def test_noise_reaches_the_training_tables_and_the_first_share_covers_every_cell():
    cfg = tiny(method="sql-sie", q_init_noise=0.1, episodes=1, share_period=1)
    res = train(cfg)
    q = res.q1
    # After the share at the end of episode 1, Eq. 6 made every cell equal across agents.
    assert torch.equal(q[:, :1].expand_as(q), q)
    assert float(q.abs().min()) > 0  # noise everywhere, none left at exactly 0
    plain = train(tiny(method="sql-sie", episodes=1))
    assert not torch.equal(plain.q1, q)


# --------------------------------------------------------------------------- step reward
def test_step_reward_is_added_to_every_move_of_an_active_agent():
    cfg = tiny(method="sql", rewards={"step": -0.25})
    worlds = trial_worlds(cfg)
    tb = tables_for(cfg, worlds, "cpu")
    scheme = cfg.reward_scheme()
    B, K = 1, tb.n_agents
    pos = tb.starts[:1].clone()
    finished = torch.zeros(B, K, dtype=torch.bool)
    finished[0, 0] = True
    out = dynamics.step(
        tb, torch.zeros(B, dtype=torch.long), pos, torch.zeros(B, K, dtype=torch.long),
        finished, torch.zeros(B, K, dtype=torch.bool), torch.ones(B, dtype=torch.bool),
    )  # fmt: skip
    r = dynamics.step_rewards(scheme, out)
    base = dynamics.step_rewards(tiny(method="sql").reward_scheme(), out)
    assert torch.equal(r - base, torch.where(out.active, -0.25, 0.0))
    assert not bool(out.active[0, 0])


def test_step_reward_shows_in_the_returns():
    a = train(tiny(method="sql", episodes=3, bonus="none"))
    b = train(tiny(method="sql", episodes=3, bonus="none", rewards={"step": -0.5}))
    # Same first episode (the tables start equal and the first decisions are drawn the same), so the
    # returns differ by -0.5 per move of each agent.
    ra, rb = a.metrics["return"][:, 0], b.metrics["return"][:, 0]
    assert a.metrics["agent_steps"][0, 0] == b.metrics["agent_steps"][0, 0]
    assert float((ra - rb).sum()) == pytest.approx(
        0.5 * float(a.metrics["agent_steps"][:, 0].sum())
    )


# --------------------------------------------------------------------------- epsilon schedules
def test_linear_schedule_meets_the_floor_where_the_episode_schedule_does():
    cfg = TrainConfig(eps_schedule="linear")
    eps = cfg.epsilon()
    n = cfg.floor_reached_episode()
    assert n == TrainConfig().floor_reached_episode() == 2995
    assert eps[0] == 1.0 and eps[n] == pytest.approx(0.05) and eps[n - 1] > 0.05
    assert bool((eps[1:] <= eps[:-1]).all()) and float(eps.min()) == pytest.approx(0.05)
    d = eps[1:n] - eps[: n - 1]
    assert torch.allclose(d, torch.full_like(d, -(0.95 / n)))


def test_step_schedule_decays_per_step_of_the_world():
    cfg = tiny(method="sql", eps_schedule="step", eps_decay=0.01)
    eps = cfg.epsilon_per_step()
    assert eps[0] == 1.0 and eps[1] == pytest.approx(0.99) and eps[-1] == pytest.approx(0.05)
    assert math.isnan(float(cfg.epsilon()[0]))  # no single epsilon per episode
    worlds = trial_worlds(cfg)
    ctx = make_context(cfg, tables_for(cfg, worlds, "cpu"))
    st: RunState = fresh_state(cfg, ctx, torch.zeros(cfg.batch, 1, 1, 4), "cpu")
    for _ in range(200):
        torch_ref.step_once(ctx, st)
    done = int(st.ep[0])
    n = int(st.out_team[0, :done].sum()) + int(st.step[0])
    assert n == 200  # an episode lasts its team steps, so the steps so far are known
    thr = torch_ref.explore_thresholds(ctx, st)
    assert int(thr[0]) == int(torch.floor(eps[min(n, len(eps) - 1)] * 2**24))


def test_step_schedule_refuses_a_table_it_cannot_hold():
    with pytest.raises(ConfigError, match="eps_decay"):
        TrainConfig(eps_schedule="step", eps_decay=1e-9, episodes=100_000)
    assert len(TrainConfig(eps_schedule="step", eps_decay=1e-9).epsilon_per_step()) == 10**7


@pytest.mark.parametrize(
    "field,value",
    [("q_init_noise", -1.0), ("q_init_dist", "normal"), ("eps_schedule", "exp"),
     ("metric_unfinished", "zero"), ("metric_failed", 1), ("metric_success", "most")],
)  # fmt: skip
def test_bad_values_of_the_new_options_name_the_field(field, value):
    with pytest.raises(ConfigError, match=field):
        TrainConfig(**{field: value})
    with pytest.raises(ConfigError, match="rewards.step"):
        TrainConfig(task=TaskConfig(rewards={"step": float("nan")}))


# --------------------------------------------------------------------------- metric readings
def hand_metrics():
    # 3 episodes, K = 4, max_steps 100: a success at 30; 3 on targets, last at 60; none on a target.
    return {
        "team_steps": torch.tensor([[30, 100, 100]]),
        "first_step": torch.tensor([[10, 20, 100]]),
        "last_arrival": torch.tensor([[30, 60, 0]]),
        "on_targets": torch.tensor([[4, 3, 0]]),
        "success": torch.tensor([[True, False, False]]),
    }


@pytest.mark.parametrize(
    "reading,team,gap,success",
    [
        (("limit", "counted", "all"), [30, 100, 100], [20, 80, 0], [1, 0, 0]),
        (("ignored", "counted", "all"), [30, 60, 100], [20, 40, 0], [1, 0, 0]),
        (("limit", "excluded", "all"), [30, None, None], [20, None, None], [1, 0, 0]),
        (("ignored", "excluded", "all_but_one"), [30, 60, None], [20, 40, None], [1, 1, 0]),
        (("limit", "counted", "all_but_one"), [30, 100, 100], [20, 80, 0], [1, 1, 0]),
    ],
)
def test_metric_readings_on_hand_made_episodes(reading, team, gap, success):
    u, f, s = reading
    r = read_episodes(hand_metrics(), 4, 100, u, f, s)

    def vals(t):
        return [None if math.isnan(x) else x for x in t[0].tolist()]

    assert vals(r["team_steps"]) == team
    assert vals(r["gap"]) == gap
    assert r["success"][0].tolist() == success


@pytest.mark.parametrize(
    "kw,field",
    [({"unfinished": "zero"}, "metric_unfinished"), ({"failed": "dropped"}, "metric_failed"),
     ({"success": "most"}, "metric_success")],
)  # fmt: skip
def test_an_unknown_reading_is_refused_naming_it(kw, field):
    with pytest.raises(ConfigError, match=field):
        read_episodes(hand_metrics(), 4, 100, **kw)


def test_ignored_refuses_runs_without_the_last_arrival():
    m = hand_metrics()
    m["last_arrival"] = torch.full((1, 3), -1)
    with pytest.raises(ValueError, match="last_arrival"):
        read_episodes(m, 4, 100, "ignored")


def test_the_summary_follows_the_metric_reading_and_learning_does_not():
    a = train(tiny(method="sql-d", episodes=40, floor_episode=20))
    b = train(tiny(method="sql-d", episodes=40, floor_episode=20, metric_failed="excluded"))
    assert torch.equal(a.q1, b.q1) and torch.equal(a.metrics["team_steps"], b.metrics["team_steps"])
    sa, sb = a.summary(), b.summary()
    ok = a.metrics["success"][:, 20:]
    if bool(ok.any()) and not bool(ok.all()):
        assert sb["team_steps_after"]["mean"] < sa["team_steps_after"]["mean"]
    assert sb["metric_reading"]["failed"] == "excluded"
    last = a.metrics["last_arrival"]
    ts = a.metrics["team_steps"]
    succ = a.metrics["success"]
    assert torch.equal(last[succ], ts[succ])  # on a success the last arrival is the team's time
    assert bool((last[~succ] < ts[~succ]).all() | (a.metrics["on_targets"][~succ] == 0).all())


# --------------------------------------------------------------------------- objective and presets
def test_objective_is_zero_at_the_paper_and_relative_otherwise():
    from swarmq_torch.study.fidelity import PAPER, objective, within_targets

    vals = {(k, m): v[0] for k, per in PAPER.items() for m, v in per.items()}
    assert objective(vals) == 0.0
    assert all(within_targets(vals).values())
    off = dict(vals)
    off[("team_steps", "sql-d")] = 128.0 * 1.6
    assert objective(off) == pytest.approx(0.6 / 6)
    assert within_targets(off)["sql-d"] is False
    off[("gap", "sql")] = None
    assert objective(off) == pytest.approx(1.6 / 6)


def test_every_preset_resolves_to_its_documented_fields_and_cites_each():
    from swarmq_torch.learn.registry import FAMILIES
    from swarmq_torch.study.presets import PRESETS, apply_preset

    assert "paper-closest" in PRESETS and "suite" in PRESETS
    for p in PRESETS.values():
        assert set(p.fields) == set(p.cites) and all(p.cites.values())
        cfg = FAMILIES[p.family].config.from_dict(apply_preset({}, p.name, p.family))
        flat = cfg.to_dict()
        for k, v in p.fields.items():
            d = flat
            for part in k.split("."):
                d = d[part]
            assert d == v, k


def test_a_set_after_a_preset_overrides_it_and_an_unknown_preset_is_named():
    from swarmq_torch.cli import build_config, make_parser
    from swarmq_torch.study.presets import PRESETS

    p = PRESETS["paper-closest"]
    key, value = next(iter(p.fields.items()))
    args = make_parser().parse_args(["train", "--out", "x", "--preset", "paper-closest"])
    assert _get(build_config(args).to_dict(), key) == value
    other = _other_value(key, value)
    args = make_parser().parse_args(
        ["train", "--out", "x", "--preset", "paper-closest", "--set", f"{key}={other}"]
    )
    assert _get(build_config(args).to_dict(), key) == _json(other)
    args = make_parser().parse_args(["train", "--out", "x", "--preset", "nope"])
    with pytest.raises(ConfigError, match="--preset"):
        build_config(args)


def _get(d, dotted):
    for part in dotted.split("."):
        d = d[part]
    return d


def _other_value(key, value):
    import json

    default = _get(TrainConfig().to_dict(), key)
    return json.dumps(default if default != value else value)


def _json(s):
    import json

    return json.loads(s)


def test_the_help_lists_the_presets(capsys):
    from swarmq_torch.cli import make_parser

    with pytest.raises(SystemExit):
        make_parser().parse_args(["train", "--help"])
    out = capsys.readouterr().out
    assert "paper-closest (tabular)" in out and "suite (deep)" in out


def test_a_preset_of_another_family_is_refused_naming_both():
    from swarmq_torch.cli import build_config, make_parser

    for method, preset, other in (("dqn-sie", "paper-closest", "suite"),
                                  ("sql-sie", "suite", "paper-closest")):  # fmt: skip
        args = make_parser().parse_args(["train", "--method", method, "--preset", preset,
                                         "--out", "x"])  # fmt: skip
        with pytest.raises(ConfigError, match=f"--preset: '{preset}' is a preset of .*{other}"):
            build_config(args)


# --------------------------------------------------------------------------- the study, small
def test_a_small_fidelity_study_runs_scores_and_reports(tmp_path, monkeypatch):
    from swarmq_torch.study import fidelity

    screens = [
        fidelity.Screen("q_init", "unstated", {"0.1": {"q_init": 0.1}, "-0.1": {"q_init": -0.1}},
                        numeric=True),
        fidelity.Screen("tie_break", "unstated", {"first": {"tie_break": "first"}}),
        fidelity.Screen("bonus", "stated", {"none": {"bonus": "none"}}),
    ]  # fmt: skip
    monkeypatch.setattr(fidelity, "SCREENS", screens)
    base = TrainConfig(
        episodes=20,
        roi_episodes=20,
        floor_episode=10,
        task=TaskConfig(max_steps=60, world=WorldConfig(**SMALL)),
    )
    res = fidelity.run_fidelity(base, tmp_path, screen_trials=1, final_trials=2, finalists=2, max_parallel=1,
                                quiet=True)  # fmt: skip
    n_metric = len(fidelity.METRIC_READINGS)
    assert len(res["screened"]) == 5 * n_metric
    assert len(res["pairs"]) == 3 * 2 * n_metric - n_metric  # tie_break and bonus have one value
    assert {s["stage"] for s in res["final"]} == {"final"}
    assert any(s["reading"] == "default=plain reading" for s in res["final"])
    plain = [s for s in res["final"] if s["metric"] == fidelity.PLAIN]
    assert plain and all(s["table"]["sql"]["team_steps"]["n"] == 2 for s in plain)
    md = (tmp_path / "fidelity.md").read_text()
    assert "Finalists" in md and "objective" in md
    # Equal configs share one run: bonus=none is SQL-D's and SQL-SIE's default already.
    import json

    trials = [
        json.loads((c / "config.json").read_text())["trials"]
        for c in (tmp_path / "cells").iterdir()
    ]
    # 10 readings x 3 methods; bonus=none is SQL-D's and SQL-SIE's own default, so those runs are
    # the default's (screen: 2 shared), and each pair with it is its other choice alone (3 shared).
    assert trials.count(1) == 10 * 3 - 2 - 2 * 2 - 2
    again = fidelity.run_fidelity(base, tmp_path, screen_trials=1, final_trials=2, finalists=2, max_parallel=1,
                                  quiet=True)  # fmt: skip
    assert [s["objective"] for s in again["final"]] == [s["objective"] for s in res["final"]]
