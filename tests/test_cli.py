"""One subprocess smoke run per command, checking the files it writes and their fields."""

import json
import subprocess
import sys
import time

import pytest

SMALLW = [
    "--set",
    "task.world.width=12",
    "--set",
    "task.world.height=12",
    "--set",
    "task.world.roi_size=4",
    "--set",
    "task.world.base_size=4",
    "--set",
    "task.max_steps=120",
]


def swarmq(*args, check=True):
    p = subprocess.run(
        [sys.executable, "-m", "swarmq_torch.cli", *args],
        capture_output=True,
        text=True,
        timeout=600,
    )
    if check and p.returncode != 0:
        raise AssertionError(
            f"swarmq {' '.join(args)} failed ({p.returncode}):\n{p.stdout}\n{p.stderr}"
        )
    return p


def test_train_render_and_resume(tmp_path):
    out = tmp_path / "run"
    p = swarmq(
        "train",
        "--method",
        "sql-sie",
        "--agents",
        "4",
        "--trials",
        "2",
        "--episodes",
        "60",
        "--quiet",
        *SMALLW,
        "--out",
        str(out),
    )
    assert "team steps after episode" in p.stdout
    for f in ("config.json", "episodes.csv", "summary.json", "learning_curve.png", "checkpoint.pt"):
        assert (out / f).is_file(), f
    s = json.loads((out / "summary.json").read_text())
    assert (
        s["method"] == "sql-sie" and s["agents"] == 4 and s["trials"] == 2 and s["episodes"] == 60
    )
    for key in (
        "team_steps_after",
        "gap_after",
        "success_after",
        "greedy_team_steps",
        "lower_bound",
    ):
        assert set(s[key]) >= {"mean", "std"}
    swarmq("render", "--run", str(out), "--out", str(tmp_path / "ep.gif"), "--frames", "5")
    swarmq("render", "--run", str(out), "--out", str(tmp_path / "ep.png"))
    assert (tmp_path / "ep.gif").read_bytes()[:3] == b"GIF"
    assert (tmp_path / "ep.png").read_bytes()[:4] == b"\x89PNG"
    # A finished run resumes to the same summary.
    swarmq("train", "--resume", "--quiet", "--out", str(out))
    s2 = json.loads((out / "summary.json").read_text())
    assert s2["team_steps_after"] == s["team_steps_after"]


# roi and exp1 by default; exp2, exp3 and sensitivity (the longest part, about 25 s) under -m slow
@pytest.mark.parametrize("what", ["roi", "exp1", *(pytest.param(w, marks=pytest.mark.slow)
                                                   for w in ("exp2", "exp3", "sensitivity"))])  # fmt: skip
def test_reproduce_parts(tmp_path, what):
    args = [
        "reproduce",
        what,
        "--trials",
        "2",
        "--episodes",
        "40",
        "--quiet",
        *SMALLW,
        "--set",
        "task.world.agents=4",
        "--set",
        "roi_episodes=60",
        "--out",
        str(tmp_path),
    ]
    if what == "sensitivity":  # the fidelity sweeps: tests/test_fidelity.py
        args.append("--no-fidelity")
    if what == "exp3":  # a 5x5 ROI holds the 3x3 box of K = 9 but not the 4x4 of K = 16
        args[-2:-2] = ["--set", "task.world.roi_size=5", "--set", "task.world.base_size=5"]
    t0 = time.perf_counter()
    swarmq(*args)
    elapsed = time.perf_counter() - t0
    res = json.loads((tmp_path / "results.json").read_text())
    part = res["parts"][what]
    assert 0 < part["wall_seconds"] < elapsed  # the part's own time, inside the command's
    md = (tmp_path / "tables.md").read_text()
    assert (tmp_path / "tables.csv").is_file()
    if what == "exp1":
        names = [r["method"] for r in part["rows"]]
        assert names == ["sql", "sql-sae", "sql-d", "sql-sie", "sql-sie+reserve"]
        assert "378.0 ± 103.2" in md and "98.5 ± 0.2" in md  # the paper's values beside ours
        assert "sql-sie vs sql" in part["tests"]
        assert (tmp_path / "figures" / "fig4_methods.png").is_file()
    if what == "roi":
        assert len(part["per_target"]) == 4 and (tmp_path / "figures" / "fig3_roi.png").is_file()
    if what == "exp2":
        assert [r["method"] for r in part["rows"]] == [
            "sql-sie P=1",
            "sql-sie P=20",
            "sql-sie P=50",
        ]
        assert all(r["auc"]["mean"] > 0 for r in part["rows"])
    if what == "exp3":
        assert [r["method"] for r in part["rows"]] == ["sql-sie K=4", "sql-sie K=9"]
        assert 16 in {int(k) for k in part["skipped"]}  # 16 agents do not fit a 4x4 ROI
    if what == "sensitivity":
        choices = {r["choice"].split(" (")[0] for r in part["rows"]}
        assert {"default", "bonus=none", "q_init=10", "tie_break=first", "map_per_trial"} <= choices


def test_bench_smoke(tmp_path):
    swarmq("bench", "--smoke", "--out", str(tmp_path))
    b = json.loads((tmp_path / "bench.json").read_text())
    row = b["rows"][0]
    for key in (
        "backend",
        "method",
        "worlds",
        "agents",
        "threads",
        "agent_steps_per_s",
        "baseline_agent_steps_per_s",
        "ratio",
        "peak_rss_mb",
    ):
        assert key in row
    assert (tmp_path / "bench.md").is_file()


def test_the_deep_bench_pairs_each_round_with_its_own_present_loop():
    """``bench --rounds R``: the loops run in a rotated order each round; a loop's ratio is its
    frames/s over the present loop's of the same round, reported as the median over the rounds."""
    from swarmq_torch.bench import _dqn_md
    from swarmq_torch.bench.deep import PHASES, combine_rounds, rotated

    assert [rotated(["a", "b", "c"], r) for r in range(4)] == [
        ["a", "b", "c"], ["b", "c", "a"], ["c", "a", "b"], ["a", "b", "c"]]  # fmt: skip
    fps = {("present", 0): 100.0, ("fused", 0): 300.0, ("present", 1): 50.0, ("fused", 1): 200.0,
           ("present", 2): 80.0, ("fused", 2): 160.0}  # fmt: skip
    phase = {"seconds": 1.0, "share": 0.5, "us_per_frame": 10.0}
    rows = [{"method": "dqn-shared", "threads": 1, "kind": k, "round": r, "frames_per_s": v,
             "agent_steps_per_s": 16 * v,
             "phases": {**{p: phase for p in (*PHASES, "other")},
                        "loss_update": dict(phase, us_per_frame=r)},
             "peak_rss_mb": 500.0 + r, "replay_bytes_per_transition": 300.0, "checkpoint_mb": 4.0}
            for (k, r), v in fps.items()]  # fmt: skip
    out = {x["kind"]: x for x in combine_rounds(rows)}
    assert out["fused"]["ratios"] == [3.0, 4.0, 2.0] and out["fused"]["ratio"] == 3.0
    assert out["fused"]["frames_per_s"] == 200.0  # the median, not the ratio of medians (2.5)
    assert out["present"]["ratio"] == 1.0 and out["fused"]["peak_rss_mb"] == 502.0
    assert out["fused"]["phases"]["loss_update"]["us_per_frame"] == 1.0
    md = "\n".join(_dqn_md(list(out.values()), None, []))
    assert "3 rounds" in md and "| 3.00 (2.00-4.00) |" in md


def test_world_command(tmp_path):
    p = swarmq(
        "world",
        "--set",
        "width=10",
        "--set",
        "height=10",
        "--set",
        "agents=1",
        "--set",
        "roi_size=3",
        "--set",
        "base_size=3",
        "--out",
        str(tmp_path / "w.json"),
    )
    assert "lower bound" in p.stdout and (tmp_path / "w.json").is_file()


@pytest.mark.parametrize(
    "args,msg",
    [
        (["train", "--method", "sql-x", "--out", "x"], "invalid choice"),
        (["train", "--episodes", "0", "--out", "x"], "must be >= 1"),
        (["train", "--set", "alpha=2", "--out", "x"], "alpha"),
        (["train", "--set", "nonsense=1", "--out", "x"], "nonsense: unknown key"),
        (["train", "--agents", "30", "--episodes", "1", "--out", "x"], "formation"),
        (["bench", "--worlds", "1,x", "--out", "x"], "--worlds"),
        (["bench", "--only", "dqn", "--rounds", "0", "--out", "x"], "--rounds"),
        (["reproduce", "exp9", "--out", "x"], "invalid choice"),
    ],
)
def test_bad_arguments(tmp_path, args, msg):
    args = [a if a != "x" else str(tmp_path / "x") for a in args]
    p = swarmq(*args, check=False)
    assert p.returncode != 0 and msg in p.stderr


def test_ctrl_c_saves_a_checkpoint_and_resume_finishes(tmp_path):
    import signal
    import time

    out = tmp_path / "run"
    args = [
        sys.executable,
        "-m",
        "swarmq_torch.cli",
        "train",
        "--method",
        "sql",
        "--trials",
        "4",
        "--episodes",
        "100000",
        "--quiet",
        "--set",
        "checkpoint_every=100000",
        "--out",
        str(out),
    ]
    p = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while not (out / "config.json").is_file() and time.time() < deadline:
        time.sleep(0.2)
    time.sleep(2.0)  # let it train past its first checkpoint
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=120)
    assert p.returncode == 130, err
    assert "checkpoint saved" in err
    from swarmq_torch.runs.checkpoint import read_checkpoint

    done = int(read_checkpoint(out / "checkpoint.pt").payload["state"]["ep"].min())
    assert 0 < done < 100000
    # Resume and finish: the saved episodes are kept and the run completes (episodes may change).
    p = swarmq("train", "--resume", "--quiet", "--episodes", str(done + 20), "--out", str(out))
    s = json.loads((out / "summary.json").read_text())
    assert s["episodes"] == done + 20 and "team steps after episode" in p.stdout


def test_toml_config_file(tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text(
        'method = "sql-d"\ntrials = 1\nepisodes = 20\n[task]\nmax_steps = 80\n'
        "[task.world]\nwidth = 12\nheight = 12\nagents = 4\nroi_size = 4\nbase_size = 4\n"
    )
    out = tmp_path / "run"
    p = swarmq("train", "--config", str(cfg), "--quiet", "--out", str(out))
    assert "note:" not in p.stderr
    saved = json.loads((out / "config.json").read_text())["task"]
    assert saved["world"]["width"] == 12 and saved["max_steps"] == 80
    bad = tmp_path / "bad.toml"
    bad.write_text("[task.world]\nwidht = 12\n")
    p = swarmq("train", "--config", str(bad), "--out", str(out), check=False)
    assert p.returncode == 2 and "task.world.widht" in p.stderr


def test_a_config_file_of_the_previous_version_still_trains_with_a_note(tmp_path):
    cfg = tmp_path / "old.toml"
    cfg.write_text(
        'method = "sql-d"\ntrials = 1\nepisodes = 20\nmax_steps = 80\nbonus = "none"\n'
        "[world]\nwidth = 12\nheight = 12\nagents = 4\nroi_size = 4\nbase_size = 4\n"
    )
    out = tmp_path / "run"
    p = swarmq("train", "--config", str(cfg), "--quiet", "--out", str(out))
    assert "note: 'world.width' is now 'task.world.width'" in p.stderr
    saved = json.loads((out / "config.json").read_text())["task"]
    assert saved["world"]["width"] == 12 and saved["max_steps"] == 80


# --------------------------------------------------------------------------- bad input, in process
SMALL_RUN = [
    "--trials",
    "2",
    "--episodes",
    "20",
    "--quiet",
    *SMALLW,
    "--set",
    "task.world.agents=4",
]


def run_main(capsys, *args):
    from swarmq_torch.cli import main

    rc = main([str(a) for a in args])
    out, err = capsys.readouterr()
    assert "Traceback" not in err
    return rc, out, err


@pytest.fixture
def finished_run(tmp_path, capsys):
    out = tmp_path / "run"
    rc, _, err = run_main(capsys, "train", "--method", "sql-d", *SMALL_RUN, "--out", out)
    assert rc == 0, err
    return out


@pytest.mark.parametrize(
    "extra,field",
    [
        (["--method", "sql-sie"], "method"),
        (["--set", "alpha=0.5"], "alpha"),
        (["--agents", "2"], "world.agents"),
        (["--seed", "7"], "seed"),
        (["--trials", "5"], "trials"),
        (["--config", "OTHER"], "gamma"),
    ],
)
def test_cli_resume_refuses_changed_options(finished_run, tmp_path, capsys, extra, field):
    other = tmp_path / "other.json"
    other.write_text(json.dumps({"gamma": 0.5}))
    extra = [str(other) if a == "OTHER" else a for a in extra]
    before = (finished_run / "summary.json").read_text()
    rc, _, err = run_main(capsys, "train", "--resume", "--quiet", *extra, "--out", finished_run)
    assert rc == 2 and "resume: these fields differ" in err and f"{field} (" in err
    assert (finished_run / "summary.json").read_text() == before  # the run is untouched


def test_cli_resume_may_extend_episodes(finished_run, capsys):
    rc, out, err = run_main(
        capsys, "train", "--resume", "--quiet", "--episodes", "30", "--out", finished_run
    )
    assert rc == 0, err
    assert json.loads((finished_run / "summary.json").read_text())["episodes"] == 30
    assert len((finished_run / "episodes.csv").read_text().splitlines()) == 1 + 2 * 30


def test_cli_branch_from_continues_a_run_into_a_new_folder(finished_run, tmp_path, capsys):
    before = {p.name: p.read_bytes() for p in finished_run.iterdir() if p.name != ".lock"}
    branch = tmp_path / "branch"
    rc, _, err = run_main(capsys, "train", "--branch-from", finished_run, "--quiet",
                          "--episodes", "30", "--out", branch)  # fmt: skip
    assert rc == 0, err
    assert {p.name: p.read_bytes() for p in finished_run.iterdir() if p.name != ".lock"} == before
    rc, _, err = run_main(capsys, "train", "--branch-from", finished_run, "--quiet",
                          "--set", "alpha=0.5", "--out", tmp_path / "other")  # fmt: skip
    assert rc == 2 and "branch_from: these fields differ" in err and "alpha (" in err
    # the same continuation as a resume in place, episode for episode
    rc, _, err = run_main(
        capsys, "train", "--resume", "--quiet", "--episodes", "30", "--out", finished_run
    )
    assert rc == 0, err
    assert (branch / "episodes.csv").read_text() == (finished_run / "episodes.csv").read_text()
    info = json.loads((branch / "run.json").read_text())
    assert info["branched_from"]["run_id"] == json.loads(before["run.json"])["run_id"]


def test_cli_refuses_a_non_empty_folder_and_force_starts_over(finished_run, capsys):
    rc, _, err = run_main(capsys, "train", "--method", "sql", *SMALL_RUN, "--out", finished_run)
    assert rc == 2 and "not empty: it holds a finished run" in err and "--force" in err
    rc, _, err = run_main(
        capsys, "train", "--method", "sql", *SMALL_RUN, "--force", "--out", finished_run
    )
    assert rc == 0, err
    assert not (finished_run / "roi_steps.csv").exists()


@pytest.mark.parametrize(
    "args,msg",
    [
        (["train", "--threads", "100000", "--backend", "torch", "--out", "OUT"], "threads: 100000"),
        (["train", *SMALL_RUN, "--out", "FILE"], "out: "),
        (["train", *SMALL_RUN, "--out", "FILE/sub"], "out: "),
        (["train", "--config", "LIST", "--out", "OUT"], "holds a list"),
        (["train", "--config", "BROKEN", "--out", "OUT"], "broken.json is not valid JSON: "),
        (
            ["train", "--set", "task.world=5", "--set", "task.world.width=3", "--out", "OUT"],
            "task.world: is 5",
        ),
        (
            ["train", "--set", "task.world.seed=1.5", "--out", "OUT"],
            "task.world.seed: must be an integer",
        ),
        (
            ["train", "--set", 'world.seed="x"', "--out", "OUT"],
            "task.world.seed: must be an integer",
        ),
        (
            ["train", "--set", "task.world.ascii_map=5", "--out", "OUT"],
            "task.world.ascii_map: expected",
        ),
        (["train", "--set", 'agent_blocking="false"', "--out", "OUT"], "agent_blocking: must be"),
        (
            ["train", "--set", 'rewards={"collision": -Infinity}', "--out", "OUT"],
            "rewards.collision",
        ),
        (["train", "--set", "rewards.target=1e39", "--out", "OUT"], "rewards.target"),
        (
            ["train", "--seed", str(2**32), "--out", "OUT"],
            "seed: must be an integer in [0, 4294967295]",
        ),
        (
            ["train", "--trials", "1000", "--episodes", str(2**31 - 1), "--out", "OUT"],
            "episodes: this run needs",
        ),
        (["train", "--resume", "--force", "--out", "OUT"], "--resume and --force"),
        (["train", "--resume", "--out", "OUT"], "resume: no run folder"),
        (
            ["train", "--resume", "--branch-from", "OUT", "--out", "OUT"],
            "--resume and --branch-from",
        ),
        (["train", "--branch-from", "OUT", "--out", "DIR"], "branch_from: no run folder"),
        (["train", "--branch-from", "", "--out", "OUT"], "--branch-from: expected the path"),
        (["world", "--out", "DIR"], "is a folder"),
        (["render", "--run", "OUT", "--out", "x.gif"], "no such folder"),
    ],
)
def test_cli_bad_input_is_one_line_with_exit_2(tmp_path, capsys, args, msg):
    (tmp_path / "file").write_text("x")
    (tmp_path / "list.json").write_text("[1, 2]")
    (tmp_path / "broken.json").write_text('{"alpha": }')
    subs = {
        "OUT": tmp_path / "out",
        "FILE": tmp_path / "file",
        "FILE/sub": tmp_path / "file" / "sub",
        "LIST": tmp_path / "list.json",
        "BROKEN": tmp_path / "broken.json",
        "DIR": tmp_path,
    }
    rc, _, err = run_main(capsys, *[subs.get(a, a) for a in args])
    assert rc == 2 and msg in err, err
    assert len(err.strip().splitlines()) == 1


def test_ctrl_c_during_roi_pretraining_says_nothing_was_saved(tmp_path):
    import signal
    import time

    out = tmp_path / "run"
    args = [sys.executable, "-m", "swarmq_torch.cli", "train", "--method", "sql-d", "--trials", "1"]
    args += ["--set", "roi_episodes=200000", "--quiet", "--out", str(out)]
    p = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while not (out / "config.json").is_file() and time.time() < deadline:
        time.sleep(0.1)
    time.sleep(1.0)
    p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=120)
    assert p.returncode == 130, err
    assert "before the first checkpoint" in err and "checkpoint saved" not in err
    assert not (out / "checkpoint.pt").exists()


def test_two_trainings_into_one_folder_at_once(tmp_path, capsys):
    import time

    out = tmp_path / "run"
    args = [sys.executable, "-m", "swarmq_torch.cli", "train", "--method", "sql", "--trials", "2"]
    args += ["--episodes", "100000", "--quiet", "--out", str(out)]
    p = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 120
        while not (out / "run.json").is_file() and time.time() < deadline:
            time.sleep(0.1)
        rc, _, err = run_main(capsys, "train", "--method", "sql", "--force", "--out", out)
        assert rc == 2 and f"in use by another swarmq run (pid {p.pid})" in err
        rc, _, err = run_main(capsys, "train", "--resume", "--out", out)
        assert rc == 2 and "in use" in err
    finally:
        p.kill()
        p.wait(timeout=60)


def test_sweep_command_smoke(tmp_path):
    out = tmp_path / "sweep"
    swarmq("sweep", "--engine", "local", "--grid", "method=sql,sql-sie", "--trials", "1",
           "--episodes", "10", "--quiet", *SMALLW, "--set", "task.world.agents=4",
           "--set", "roi_episodes=20", "--out", str(out))  # fmt: skip
    rows = json.loads((out / "results.json").read_text())["rows"]
    assert [r["status"] for r in rows] == ["done", "done"] and (out / "report.md").is_file()


def test_train_with_a_preset_and_a_set_after_it(tmp_path):
    out = tmp_path / "run"
    swarmq("train", "--method", "sql-d", "--trials", "1", "--episodes", "20", "--quiet",
           "--preset", "paper-closest", "--set", "q_init=0.002", *SMALLW,
           "--set", "task.world.agents=4", "--set", "roi_episodes=20", "--out", str(out))  # fmt: skip
    saved = json.loads((out / "config.json").read_text())
    assert saved["q_init"] == 0.002 and saved["metric_failed"] == "excluded"
    summary = json.loads((out / "summary.json").read_text())
    assert summary["metric_reading"]["failed"] == "excluded"
    p = swarmq("train", "--preset", "nope", "--out", str(tmp_path / "x"), check=False)
    assert p.returncode == 2 and "--preset" in p.stderr
