"""A property of the whole command line (issue #20): any combination of bad values, for any field of
any command, ends in exit status 2 with one line naming a field it was given, and no traceback."""

from __future__ import annotations

import json

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from swarmq_torch.cli import main
from swarmq_torch.config import field_checks
from swarmq_torch.learn import registry
from swarmq_torch.learn.deep.config import MixConfig
from swarmq_torch.sim.dynamics import RewardScheme
from swarmq_torch.sim.maps import MapDistribution
from swarmq_torch.sim.task import TaskConfig
from swarmq_torch.sim.world import WorldConfig


def _bad_fields(family) -> list[tuple[str, object]]:
    """``(dotted field, bad value)`` of every field a family's config nests."""
    parts = [("", family.config), ("task.", TaskConfig), ("task.world.", WorldConfig),
             ("task.rewards.", RewardScheme)]  # fmt: skip
    if family is registry.DEEP:
        parts += [("task.maps.", MapDistribution), ("mix.", MixConfig)]
    out = []
    for prefix, cls in parts:
        for name, chk in field_checks(cls).items():
            out += [(prefix + name, bad) for bad in chk.bad_values()]
    return out


CONFIG_COMMANDS = {
    "train": lambda out: ["train", "--out", out],
    "sweep": lambda out: ["sweep", "--grid", "seed=1,2", "--engine", "local", "--out", out],
    "reproduce": lambda out: ["reproduce", "exp1", "--out", out],  # the tabular methods only
}
#: The options of the commands that take no config, each with values it must refuse.
OPTION_CASES = {
    "evaluate": [("--n-maps", "0"), ("--n-maps", "1000000000"), ("--episodes", "0"),
                 ("--episodes", "x"), ("--epsilon", "2"), ("--epsilon", "nan"), ("--seed", "-1"),
                 ("--seed", str(2**40))],
    "render": [("--trial", "-1"), ("--frames", "1"), ("--trial", "1e3")],
}  # fmt: skip
WORLD_CASES = [
    (name, bad) for name, chk in field_checks(WorldConfig).items() for bad in chk.bad_values()
]


def _run(capsys, argv) -> tuple[int, str]:
    try:
        rc = main([str(a) for a in argv])
    except SystemExit as e:  # argparse's own refusals
        rc = e.code
    return rc, capsys.readouterr().err


def _check(rc, err, names) -> None:
    assert rc == 2, err
    assert "Traceback" not in err
    lines = [ln for ln in err.strip().splitlines() if not ln.startswith("usage:") and ln.strip()]
    assert len(lines) == 1 or err.lstrip().startswith("usage:"), err
    assert any(n in err for n in names), (names, err)


def _json(v) -> str:
    return json.dumps(v)


@settings(
    max_examples=80, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(data=st.data())
def test_bad_config_values_on_any_config_command(tmp_path, capsys, data):
    fam = data.draw(st.sampled_from(list(registry.FAMILIES.values())))
    method = data.draw(
        st.sampled_from([m.name for m in registry.METHODS.values() if m.family is fam])
    )
    cmds = [c for c in CONFIG_COMMANDS if fam is registry.TABULAR or c != "reproduce"]
    cmd = data.draw(st.sampled_from(cmds))
    bad = data.draw(st.lists(st.sampled_from(_bad_fields(fam)), min_size=1, max_size=3,
                             unique_by=lambda fv: fv[0]))  # fmt: skip
    if any(f == "method" for f, _ in bad):
        bad = [fv for fv in bad if fv[0] == "method"]  # a bad method names the method alone
    argv = [*CONFIG_COMMANDS[cmd](tmp_path / "out"), "--method", method]
    if bad[0][0] == "method":
        argv = argv[:-2]
    for f, v in bad:
        argv += ["--set", f"{f}={_json(v)}"]
    rc, err = _run(capsys, argv)
    names = [f for f, _ in bad] + [f.rsplit(".", 1)[0] for f, _ in bad]
    _check(rc, err, names)


@pytest.mark.parametrize("cmd,option,value", [(c, o, v) for c, cases in OPTION_CASES.items()
                                               for o, v in cases])  # fmt: skip
def test_bad_options_of_evaluate_and_render(tmp_path, capsys, cmd, option, value):
    out = tmp_path / ("r.json" if cmd == "evaluate" else "r.gif")
    rc, err = _run(capsys, [cmd, "--run", tmp_path / "none", option, value, "--out", out])
    _check(rc, err, [option, option.lstrip("-").replace("-", "_")])


@settings(
    max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(case=st.sampled_from(WORLD_CASES))
def test_bad_world_values_on_the_world_command(capsys, case):
    name, bad = case
    rc, err = _run(capsys, ["world", "--set", f"{name}={_json(bad)}"])
    _check(rc, err, [name])
