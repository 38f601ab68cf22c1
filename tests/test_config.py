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
from swarmq_torch.learn.tabular.config import TrainConfig, load_config
from swarmq_torch.sim.dynamics import RewardScheme
from swarmq_torch.sim.world import WorldConfig, make_world

CLASSES = {"config": TrainConfig, "world": WorldConfig, "rewards": RewardScheme}


def _cases():
    for prefix, cls in CLASSES.items():
        checks = field_checks(cls)
        # Every field declares a check: none can slip past validation.
        assert set(checks) == {f.name for f in dataclasses.fields(cls)}, cls
        for name, chk in checks.items():
            for i, bad in enumerate(chk.bad_values()):
                yield pytest.param(prefix, name, bad, id=f"{prefix}.{name}-{i}")


@pytest.mark.parametrize("prefix,name,bad", list(_cases()))
def test_every_field_refuses_bad_values_naming_it(prefix, name, bad):
    if prefix == "config":
        build, where = (lambda v: TrainConfig.from_dict({name: v})), name
    elif prefix == "world":
        build, where = (lambda v: TrainConfig.from_dict({"world": {name: v}})), f"world.{name}"
    else:
        build, where = (lambda v: TrainConfig(rewards={name: v})), f"rewards.{name}"
    with pytest.raises(ConfigError) as e:
        build(bad)
    assert e.value.field == where and str(e.value).startswith(f"{where}: ")


def test_good_values_are_kept_exactly():
    c = TrainConfig(seed=2**32 - 1, alpha=1, agent_blocking=True, world={"seed": 5})
    assert c.seed == 2**32 - 1 and c.alpha == 1.0 and isinstance(c.alpha, float)
    assert c.agent_blocking is True and c.world.seed == 5


@pytest.mark.parametrize(
    "kw,field",
    [
        (dict(seed=2**32), "seed"),
        (dict(seed=2**63), "seed"),
        (dict(trials=True), "trials"),
        (dict(agent_blocking="false"), "agent_blocking"),
        (dict(map_per_trial=1), "map_per_trial"),
        (dict(rewards={"collision": float("-inf")}), "rewards.collision"),
        (dict(rewards={"target": 1e39}), "rewards.target"),
        (dict(world={"seed": "x"}), "world.seed"),
        (dict(world={"seed": 1.5}), "world.seed"),
        (dict(world={"ascii_map": 5}), "world.ascii_map"),
        (dict(world=5), "world"),
        (dict(map_per_trial=True, trials=3, world={"seed": 2**32 - 2}), "world.seed"),
    ],
)
def test_issue_cases_are_refused(kw, field):
    with pytest.raises(ConfigError, match=f"^{field}: "):
        TrainConfig.from_dict(kw)


def test_dotted_overrides_and_replace():
    c = TrainConfig().replace({"world.width": 20, "alpha": 0.5})
    assert c.world.width == 20 and c.alpha == 0.5 and TrainConfig().world.width == 50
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
            {"world": {"obstacle_map": "maps/m.txt", "roi": [2, 2, 1, 1], "base": [0, 0, 1, 1]}}
        )
    )
    monkeypatch.chdir("/")
    cfg = TrainConfig.from_dict(load_config(tmp_path / "c.json"))
    assert cfg.world.obstacle_map == str(tmp_path / "maps" / "m.txt")
    assert make_world(cfg.world).n_agents == 1


def test_a_map_with_targets_but_no_starts_is_refused():
    with pytest.raises(ConfigError, match="^obstacle_map: the map marks 2 targets"):
        make_world(
            WorldConfig(ascii_map=["T..", "...", "..T"], roi=[0, 2, 1, 1], base=[2, 0, 1, 1])
        )
