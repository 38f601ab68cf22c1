"""The README's Python API runs as written (sizes shrunk), so its example cannot drift from the API."""

import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"

#: What the test shrinks (each must appear in the README exactly as written here).
SHRINK = {
    'TrainConfig(method="sql-sie", trials=10, episodes=4000)': 'TrainConfig(method="sql-sie", trials=2, episodes=30, roi_episodes=20)',
    "trials=5, episodes=3000": "trials=2, episodes=30, roi_episodes=20",
    "frames=20_000, eval_maps=10": (
        "frames=512, learning_starts=256, eval_maps=1, eval_max_steps=20, "
        'task={"maps": {"n_train": 4}, "max_steps": 20}'
    ),
    "env.rollout(100,": "env.rollout(5,",
}


def api_block() -> str:
    text = README.read_text()
    section = text[text.index("## Python API") :]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


def test_the_readme_python_api_runs(tmp_path, monkeypatch):
    src = api_block()
    for old, new in SHRINK.items():
        assert src.count(old) == 1, f"the README no longer has {old!r}; update SHRINK"
        src = src.replace(old, new)
    monkeypatch.chdir(tmp_path)
    g: dict = {}
    exec(compile(src, str(README), "exec"), g)
    assert tuple(g["res"].summary()) and (tmp_path / "runs" / "ring" / "summary.json").is_file()
    assert (tmp_path / "runs" / "dqn-small" / "maps.json").is_file()
    # The shapes the README's comments promise.
    assert tuple(g["td"]["next", "agents", "observation"].shape) == (4, 5, 16, 610)
    assert tuple(g["env"].render().shape) == (4, 400, 400, 3)
