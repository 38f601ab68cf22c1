"""Config validation: every field of every config dataclass refuses bad values, naming the field.

The bad values come from each field's declared check, so a new field is covered automatically."""

import dataclasses
import json

import pytest

from swarmq_torch.config import (
    ConfigError,
    apply_overrides,
    field_checks,
    flatten,
    load_file,
    parse_assignment,
)
from swarmq_torch.learn.deep.config import DQNConfig, MixConfig
from swarmq_torch.learn.tabular.config import TrainConfig, load_config
from swarmq_torch.sim.dynamics import RewardScheme
from swarmq_torch.sim.maps import MapDistribution
from swarmq_torch.sim.task import TaskConfig
from swarmq_torch.sim.world import WorldConfig, make_world

#: Each config class, how to build a config with one of its fields set, and the dotted name an error
#: must give (the family configs nest the task, the task nests the world, the maps and the rewards).
CLASSES = {
    "config": (TrainConfig, lambda n, v: TrainConfig.from_dict({n: v}), "{}"),
    "deep": (DQNConfig, lambda n, v: DQNConfig.from_dict({n: v}), "{}"),
    "task": (TaskConfig, lambda n, v: TrainConfig.from_dict({"task": {n: v}}), "task.{}"),
    "world": (WorldConfig, lambda n, v: TrainConfig.from_dict({"task": {"world": {n: v}}}),
              "task.world.{}"),
    "maps": (MapDistribution, lambda n, v: DQNConfig.from_dict({"task": {"maps": {n: v}}}),
             "task.maps.{}"),
    "rewards": (RewardScheme, lambda n, v: TrainConfig.from_dict({"task": {"rewards": {n: v}}}),
                "task.rewards.{}"),
    "mix": (MixConfig, lambda n, v: DQNConfig.from_dict({"mix": {n: v}}), "mix.{}"),
}  # fmt: skip


def _cases():
    for prefix, (cls, _, _) in CLASSES.items():
        checks = field_checks(cls)
        # Every field declares a check: none can slip past validation.
        assert set(checks) == {f.name for f in dataclasses.fields(cls)}, cls
        for name, chk in checks.items():
            for i, bad in enumerate(chk.bad_values()):
                yield pytest.param(prefix, name, bad, id=f"{prefix}.{name}-{i}")


@pytest.mark.parametrize("prefix,name,bad", list(_cases()))
def test_every_field_refuses_bad_values_naming_it(prefix, name, bad):
    _, build, where = CLASSES[prefix]
    where = where.format(name)
    with pytest.raises(ConfigError) as e:
        build(name, bad)
    assert e.value.field == where and str(e.value).startswith(f"{where}: ")


def test_good_values_are_kept_exactly():
    c = TrainConfig(
        seed=2**32 - 1, alpha=1, task=TaskConfig(agent_blocking=True, world={"seed": 5})
    )
    assert c.seed == 2**32 - 1 and c.alpha == 1.0 and isinstance(c.alpha, float)
    assert c.task.agent_blocking is True and c.task.world.seed == 5


@pytest.mark.parametrize(
    "kw,field",
    [
        (dict(seed=2**32), "seed"),
        (dict(seed=2**63), "seed"),
        (dict(seed=10**400), "seed"),
        (dict(alpha=10**400), "alpha"),
        (dict(trials=True), "trials"),
        (dict(task={"agent_blocking": "false"}), "task.agent_blocking"),
        (dict(map_per_trial=1), "map_per_trial"),
        (dict(task={"rewards": {"collision": float("-inf")}}), "task.rewards.collision"),
        (dict(task={"rewards": {"target": 1e39}}), "task.rewards.target"),
        (dict(task={"rewards": {"nope": 1}}), "task.rewards.nope"),
        (dict(task={"world": {"seed": "x"}}), "task.world.seed"),
        (dict(task={"world": {"seed": 1.5}}), "task.world.seed"),
        (dict(task={"world": {"ascii_map": 5}}), "task.world.ascii_map"),
        (dict(task={"world": 5}), "task.world"),
        (dict(task={"maps": {}}), "task.maps"),
        (
            dict(map_per_trial=True, trials=3, task={"world": {"seed": 2**32 - 2}}),
            "task.world.seed",
        ),
        # Old (0.1) names go to their new places, and are checked there.
        (dict(world={"seed": "x"}), "task.world.seed"),
        (dict(bonus="sometimes"), "task.rewards.bonus"),
    ],
)
def test_issue_cases_are_refused(kw, field):
    with pytest.raises(ConfigError, match=f"^{field}: "):
        TrainConfig.from_dict(kw)


def test_deep_fields_whose_meaning_changed_are_refused_with_the_new_name():
    with pytest.raises(
        ConfigError, match="^share_period: no longer a field: renamed distill_every"
    ):
        DQNConfig.from_dict({"share_period": 10})
    d = DQNConfig.from_dict({"eps_start": 0.5, "maps": {"width": 20, "agents": 3, "n_train": 8}})
    assert (d.eps0, d.task.world.width, d.task.world.agents, d.task.maps.n_train) == (0.5, 20, 3, 8)
    assert d.task.max_steps == 300  # the deep family's own default stays under a partial task


def test_a_mutated_config_is_checked_again_at_every_entry_point():
    from swarmq_torch import train

    cfg = TrainConfig(episodes=2, trials=1)
    cfg.gamma = float("nan")
    with pytest.raises(ConfigError, match="^gamma: "):
        train(cfg)
    with pytest.raises(ConfigError, match="^resume: resume and force"):
        train(TrainConfig(episodes=2, trials=1), out="/nonexistent/x", resume=True, force=True)


def test_dotted_overrides_and_replace():
    c = TrainConfig().replace({"task.world.width": 20, "alpha": 0.5})
    assert c.task.world.width == 20 and c.alpha == 0.5 and TrainConfig().task.world.width == 50
    assert TrainConfig().replace({"world.width": 20}).task.world.width == 20  # the 0.1 name
    old = TrainConfig().replace({"rewards": {"step": -1.0}, "bonus": "add"})
    assert old.task.rewards == {"step": -1.0, "bonus": "add"}  # bonus after rewards, as in 0.1
    with pytest.raises(ConfigError, match="^world: is 5, not a table"):
        apply_overrides({}, [("world", 5), ("world.width", 3)])
    assert parse_assignment("a.b=[1, 2]") == ("a.b", [1, 2])
    assert parse_assignment("bonus=none") == ("bonus", "none")
    for bad in ("noequals", "=3", "a..b=1"):
        with pytest.raises(ConfigError, match="^--set"):
            parse_assignment(bad)
    assert flatten({"a": 1, "world": {"w": 2}, "rewards": {"x": 1}}) == {
        "a": 1,
        "world.w": 2,
        "rewards": {"x": 1},
    }


def test_duplicate_keys_in_a_json_config_are_refused(tmp_path):
    p = tmp_path / "c.json"
    p.write_text('{"alpha": 0.5, "alpha": 0.7}')
    with pytest.raises(ConfigError, match="'alpha' is given twice"):
        load_config(p)


def test_config_files_name_the_file_and_place(tmp_path):
    p = tmp_path / "c.json"
    p.write_text('{"alpha": 0.5,,}')
    with pytest.raises(ConfigError, match=r"^config: .*c\.json is not valid JSON: .*line 1"):
        load_config(p)
    p.write_text("[1, 2]")
    with pytest.raises(ConfigError, match="holds a list"):
        load_config(p)
    t = tmp_path / "c.toml"
    t.write_text("alpha = = 1")
    with pytest.raises(ConfigError, match=r"c\.toml is not valid TOML"):
        load_config(t)
    with pytest.raises(ConfigError, match="no such file"):
        load_file(tmp_path / "missing.json")
    with pytest.raises(ConfigError, match="is not a file"):
        load_file(tmp_path)


def test_relative_map_paths_are_taken_from_the_config_file(tmp_path, monkeypatch):
    (tmp_path / "maps").mkdir()
    (tmp_path / "maps" / "m.txt").write_text("..T\n...\nA..\n")
    (tmp_path / "c.json").write_text(
        json.dumps(
            {
                "task": {
                    "world": {
                        "obstacle_map": "maps/m.txt",
                        "roi": [2, 2, 1, 1],
                        "base": [0, 0, 1, 1],
                    }
                }
            }  # fmt: skip
        )
    )
    monkeypatch.chdir("/")
    cfg = TrainConfig.from_dict(load_config(tmp_path / "c.json"))
    assert cfg.task.world.obstacle_map == str(tmp_path / "maps" / "m.txt")
    assert make_world(cfg.task.world).n_agents == 1


def test_a_map_with_targets_but_no_starts_is_refused():
    with pytest.raises(ConfigError, match="^obstacle_map: the map marks 2 targets"):
        make_world(
            WorldConfig(ascii_map=["T..", "...", "..T"], roi=[0, 2, 1, 1], base=[2, 0, 1, 1])
        )
