"""FormationEnv in other libraries' hands: TorchRL's multi-agent scripts and PPO tutorial, the options
MARL libraries expect (one-hot actions, action masks, a global state, per-agent flags left out),
PettingZoo (+ SuperSuit + Stable-Baselines3), Gymnasium, BenchMARL's task API, and the recipe script.
docs/world.md ("Ecosystems") is the table of what works; each row has its test here."""

import json
import math
import subprocess
import sys
import types
from pathlib import Path

import numpy as np
import pytest
import torch
import torchrl_paths as paths
from torchrl.data import Composite, OneHot
from torchrl.envs import TransformedEnv, check_env_specs
from torchrl.record import PixelRenderTransform

from conftest import SMALL, tiny_world
from swarmq_torch.envs.formation import FormationEnv
from swarmq_torch.sim.observations import OBS_KINDS
from swarmq_torch.sim.world import WorldConfig

ROOT = Path(__file__).resolve().parents[1]
# TorchRL's scripts build their collectors without auto_register_policy_transforms; so do their paths.
pytestmark = pytest.mark.filterwarnings(
    "ignore:The env passed to Collector is missing:FutureWarning"
)
UP, DOWN, LEFT, RIGHT = range(4)
TINY = WorldConfig(width=6, height=6, agents=2, roi_size=3, base_size=3, obstacle_density=0.0)


def script_env(**kw):
    """The env line of TorchRL's scripts, for FormationEnv (docs/world.md)."""
    return FormationEnv(TINY, batch_size=4, max_steps=15, seed=0, **{"agent_flags": False, **kw})


def finite(losses, n):
    return len(losses) == n and all(math.isfinite(x) for x in losses)


# --------------------------------------------------------------------------- TorchRL's scripts
@pytest.mark.parametrize(
    "name,run",
    [
        ("iql", lambda: paths.iql(script_env())),
        ("qmix", lambda: paths.qmix_vdn(script_env(), "qmix")),
        ("qmix-global-state", lambda: paths.qmix_vdn(script_env(), "qmix", state_key="state")),
        ("vdn", lambda: paths.qmix_vdn(script_env(), "vdn")),
        ("discrete-sac", lambda: paths.discrete_sac(script_env(), categorical=True)),
        ("discrete-sac-one-hot",
         lambda: paths.discrete_sac(script_env(categorical_actions=False), categorical=False)),
        ("mappo", lambda: paths.mappo_ippo(script_env(), centralised=True)),
        ("ippo-one-hot",
         lambda: paths.mappo_ippo(script_env(categorical_actions=False), centralised=False,
                                  categorical=False)),
    ],
)  # fmt: skip
def test_torchrl_multiagent_script_paths_train(name, run):
    assert finite(run(), 3 * 2), name


def test_the_scripts_done_transform_needs_agent_flags_off():
    # Why agent_flags exists: the scripts' postproc writes expanded root flags over the env's own
    # per-agent flags in the collector's reused batch, and the second batch cannot be written.
    with pytest.raises(RuntimeError, match="single memory location"):
        paths.iql(script_env(agent_flags=True))


@pytest.mark.parametrize("agent_flags", [True, False])
def test_the_ppo_tutorial_loop_runs_unchanged(agent_flags):
    means = paths.ppo_tutorial_loop(script_env(agent_flags=agent_flags))
    assert len(means) == 3 and all(math.isfinite(m) for m in means)


def test_the_action_leaf_spec_is_read_as_the_scripts_read_it():
    env = script_env()
    assert env.action_key == ("agents", "action")
    assert env.full_action_spec[env.action_key].space.n == 4
    assert env.full_action_spec_unbatched[env.action_key].shape == (2,)
    # TorchRL returns the Composite for a nested action key (docs/world.md says which form to use).
    assert isinstance(env.action_spec, Composite)


# --------------------------------------------------------------------------- the env's options
def test_one_hot_actions_step_as_their_categorical_index():
    cat, hot = script_env(agent_flags=True), script_env(agent_flags=True, categorical_actions=False)
    assert isinstance(hot.full_action_spec["agents", "action"], OneHot)
    check_env_specs(hot)
    a = hot.rand_action()["agents", "action"]
    assert a.shape == (4, 2, 4) and a.dtype == torch.bool and (a.sum(-1) == 1).all()
    torch.manual_seed(0)
    acts = torch.randint(0, 4, (12, 4, 2))
    cat.reset(), hot.reset()
    for t in range(12):
        oc, _, _ = cat.advance(acts[t])
        oh, _, _ = hot.advance(torch.nn.functional.one_hot(acts[t], 4).bool())
        assert torch.equal(oc.pos, oh.pos)


@pytest.mark.parametrize("bad", ["two-ones", "shape"])
def test_bad_one_hot_actions_are_refused(bad):
    env = script_env(categorical_actions=False)
    env.reset()
    a = torch.zeros(4, 2, 4, dtype=torch.bool)
    a[..., 0] = True
    if bad == "two-ones":
        a[0, 0, 1] = True
    else:
        a = a[..., :3]
    with pytest.raises(ValueError, match="^action: "):
        env.advance(a)


def test_action_mask_is_the_legal_moves_and_only_action_0_once_finished():
    # Agent 0 at (0,1) beside the west edge; agent 1 reaches the target above it at step 1.
    w = tiny_world(["....T", "A...T", "....A"], roi=[4, 1, 1, 2], base=[0, 0, 1, 2])
    env = FormationEnv(w, batch_size=1, max_steps=6)
    td = env.reset()
    assert td["agents", "action_mask"][0].tolist() == [
        [True, True, False, True],
        [True, False, True, False],
    ]
    td["agents", "action"] = torch.tensor([[RIGHT, UP]])
    nxt = env.step(td)["next"]
    assert nxt["agents", "action_mask"][0, 1].tolist() == [True, False, False, False]
    assert nxt["agents", "action_mask"][0, 0].tolist() == [True, True, True, True]


def test_action_mask_excludes_leaving_a_walled_roi():
    w = tiny_world(["T.", "..", "A."], roi=[0, 1, 2, 2], base=[0, 0, 1, 1])
    env = FormationEnv(w, batch_size=1, max_steps=6, roi_border="wall")
    env.reset()
    env.advance(torch.tensor([[UP]]))  # into the ROI at (0, 1)
    assert env.action_mask()[0, 0].tolist() == [True, False, False, True]


@pytest.mark.parametrize("seed", range(3))
def test_a_policy_that_keeps_to_the_mask_never_collides(seed):
    env = FormationEnv(WorldConfig(**{**SMALL, "seed": seed, "obstacle_density": 0.2}), batch_size=8,
                       max_steps=40, seed=seed)  # fmt: skip
    env.reset()
    g = torch.Generator().manual_seed(seed)
    for _ in range(60):
        mask = env.action_mask()
        a = torch.multinomial(mask.reshape(-1, 4).float(), 1, generator=g).reshape(mask.shape[:2])
        out, _, _ = env.advance(a)
        assert not out.collided.any()
        env.reset_worlds(env.over.clone())


def test_global_state_is_coords_and_taken_targets():
    env = FormationEnv(WorldConfig(**SMALL), batch_size=3, max_steps=20, seed=1)
    td = env.rollout(25, break_when_any_done=False)
    state = td["next", "state"]
    assert state.shape == (3, 25, 12) and env.full_observation_spec["state"].is_in(state[:, 0])
    coords = td["next", "agents", "coords"].reshape(3, 25, 8)
    assert torch.equal(state[..., :8], coords)
    assert torch.equal(state[..., 8:], td["next", "taken"].float())


def test_agent_flags_off_leaves_the_per_agent_flags_out():
    env = script_env()
    check_env_specs(env)
    keys = set(env.full_observation_spec.keys(True, True))
    assert not keys & {("agents", "terminated"), ("agents", "truncated"), ("agents", "done")}
    assert env.done_keys == ["done", "terminated", "truncated"]


@pytest.mark.parametrize("name", ["categorical_actions", "agent_flags"])
def test_flag_options_refuse_non_booleans(name):
    with pytest.raises(ValueError, match=f"^{name}: "):
        FormationEnv(TINY, **{name: "yes"})


def test_pixel_render_transform_and_video_recorder_work_with_the_default_render_mode(tmp_path):
    from torchrl.envs import Compose
    from torchrl.record import VideoRecorder
    from torchrl.record.loggers.csv import CSVLogger

    logger = CSVLogger(exp_name="video", log_dir=str(tmp_path), video_format="pt")
    recorder = VideoRecorder(logger, tag="formation")
    env = TransformedEnv(
        FormationEnv(TINY, batch_size=2, max_steps=10), Compose(PixelRenderTransform(), recorder)
    )
    td = env.rollout(5, break_when_any_done=False)
    assert td["pixels"].shape[:2] == (2, 5) and td["pixels"].dtype == torch.uint8
    recorder.dump()
    assert list((tmp_path / "video" / "videos").iterdir())


# --------------------------------------------------------------------------- PettingZoo
def pz_env(inert=False, **kw):
    from swarmq_torch.envs.pettingzoo import FormationParallelEnv

    kw = {"max_steps": 40, **kw}
    return FormationParallelEnv(
        WorldConfig(width=10, height=10, agents=4), inert_agents=inert, **kw
    )


@pytest.mark.parametrize("inert", [False, True])
@pytest.mark.parametrize("obs", OBS_KINDS)
def test_pettingzoo_api_seed_and_aec_tests(obs, inert):
    from pettingzoo.test import api_test, parallel_api_test, parallel_seed_test
    from pettingzoo.utils.conversions import parallel_to_aec

    parallel_api_test(pz_env(inert, obs=obs), num_cycles=200)
    parallel_seed_test(lambda: pz_env(inert, obs=obs))
    api_test(parallel_to_aec(pz_env(inert, obs=obs)), num_cycles=100)
    env = pz_env(inert, obs=obs)
    obs0, infos = env.reset(seed=1)
    assert set(obs0) == set(env.possible_agents) and env.state_space.contains(env.state())
    assert infos["agent_0"]["action_mask"].dtype == np.int8


def test_pettingzoo_render_and_max_cycles_tests():
    from pettingzoo.test import max_cycles_test, render_test
    from pettingzoo.utils.conversions import parallel_to_aec

    render_test(lambda render_mode=None: parallel_to_aec(pz_env(render_mode=render_mode)))
    mod = types.SimpleNamespace(
        parallel_env=lambda max_cycles: pz_env(max_steps=max_cycles),
        env=lambda max_cycles: parallel_to_aec(pz_env(max_steps=max_cycles)),
    )
    max_cycles_test(mod)


def test_inert_agents_stay_until_the_episode_ends():
    w = tiny_world(["....T", "A...T", "....A"], roi=[4, 1, 1, 2], base=[0, 0, 1, 2])
    from swarmq_torch.envs.pettingzoo import FormationParallelEnv

    env = FormationParallelEnv(w, inert_agents=True, max_steps=6)
    env.reset(seed=0)
    _, rew, term, trunc, _ = env.step({"agent_0": RIGHT, "agent_1": UP})  # agent 1 takes its target
    assert (
        env.agents == ["agent_0", "agent_1"] and not any(term.values()) and not any(trunc.values())
    )
    for _ in range(4):
        _, rew, term, trunc, _ = env.step({"agent_0": LEFT, "agent_1": DOWN})
        assert rew["agent_1"] == 0.0  # inert: ignored actions, no step reward
    _, rew, term, trunc, _ = env.step({"agent_0": LEFT, "agent_1": DOWN})
    assert all(trunc.values()) and not any(term.values()) and env.agents == []
    plain = FormationParallelEnv(w, max_steps=6)
    plain.reset(seed=0)
    _, _, term, _, _ = plain.step({"agent_0": RIGHT, "agent_1": UP})
    assert term == {"agent_0": False, "agent_1": True} and plain.agents == ["agent_0"]


def test_supersuit_vector_env_without_black_death():
    ss = pytest.importorskip("supersuit")
    pz = pz_env(inert=True, max_steps=12, obs="coords")
    F = pz.observation_space("agent_0").shape[0]
    vec = ss.concat_vec_envs_v1(
        ss.pettingzoo_env_to_vec_env_v1(pz), 2, num_cpus=0, base_class="gymnasium"
    )
    obs, _ = vec.reset(seed=0)
    assert obs.shape == (8, F)
    for _ in range(30):  # through two episode ends
        obs, rew, term, trunc, _ = vec.step(np.random.default_rng(0).integers(0, 4, vec.num_envs))
    assert obs.shape == (8, F) and rew.shape == (8,)


def test_stable_baselines3_ppo_on_the_supersuit_vector_env(tmp_path):
    ss = pytest.importorskip("supersuit")
    sb3 = pytest.importorskip("stable_baselines3")
    vec = ss.pettingzoo_env_to_vec_env_v1(pz_env(inert=True, max_steps=12, obs="coords"))
    vec = ss.concat_vec_envs_v1(vec, 2, num_cpus=0, base_class="stable_baselines3")
    # No seed= here: SuperSuit's ConcatVecEnv has no seed() for SB3 to call (docs/world.md).
    model = sb3.PPO("MlpPolicy", vec, n_steps=32, batch_size=64, n_epochs=1, device="cpu")
    # SB3's default logger makes a folder in the system temp dir; keep it in the test's own.
    model.set_logger(sb3.common.logger.configure(str(tmp_path), []))
    model.learn(256)
    assert model.num_timesteps >= 256


@pytest.mark.parametrize("inert", [False, True])
def test_torchrl_pettingzoo_wrapper_round_trip_carries_the_state(inert):
    from torchrl.envs import PettingZooWrapper

    pz = pz_env(inert, max_steps=20)
    env = PettingZooWrapper(pz, categorical_actions=True, use_mask=not inert, return_state=True,
                            group_map={"agents": pz.possible_agents})  # fmt: skip
    check_env_specs(env)
    td = env.rollout(25)
    assert td["state"].shape[-1] == 12 and td["agents", "action_mask"].shape[-1] == 4
    assert torch.equal(td["next", "state"][-1], torch.as_tensor(pz.state()))


# --------------------------------------------------------------------------- Gymnasium
@pytest.mark.parametrize("obs", OBS_KINDS)
def test_gymnasium_env_passes_check_env(obs):
    import gymnasium as gym
    from gymnasium.utils.env_checker import check_env

    from swarmq_torch.envs.gymnasium_env import ENV_ID

    env = gym.make(ENV_ID, obs=obs, width=6, height=6, max_steps=20, render_mode="rgb_array")
    check_env(env.unwrapped)
    a, b = gym.make(ENV_ID, obs=obs), gym.make(ENV_ID, obs=obs)
    assert np.array_equal(a.reset(seed=3)[0], b.reset(seed=3)[0])


def test_gymnasium_env_by_module_path_terminates_on_the_target():
    import gymnasium as gym

    w = tiny_world(["..T", "...", "A.."], roi=[2, 2, 1, 1], base=[0, 0, 1, 1])
    env = gym.make("swarmq_torch.envs.gymnasium_env:swarmq/Formation-v0", world=w, max_steps=10)
    obs, info = env.reset(seed=0)
    assert info["action_mask"].tolist() == [1, 0, 0, 1]
    for a in (UP, UP, RIGHT):
        obs, r, term, trunc, info = env.step(a)
        assert not term
    obs, r, term, trunc, info = env.step(RIGHT)
    assert term and not trunc and r > 0


@pytest.mark.parametrize(
    "kw,match",
    [({"agents": 2}, "^world.agents: "), ({"render_mode": "svg"}, "^render_mode: "),
     ({"world": TINY, "width": 4}, "^world: ")],
)  # fmt: skip
def test_gymnasium_env_refuses_bad_arguments(kw, match):
    from swarmq_torch.envs.gymnasium_env import FormationGymEnv

    with pytest.raises(ValueError, match=match):
        FormationGymEnv(**kw)


def test_gymnasium_env_refuses_bad_actions():
    from swarmq_torch.envs.gymnasium_env import FormationGymEnv

    env = FormationGymEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match="^action: "):
        env.step(7)


def test_torchrl_gym_wrapper_round_trip():
    from torchrl.envs import GymWrapper

    from swarmq_torch.envs.gymnasium_env import FormationGymEnv

    env = GymWrapper(FormationGymEnv(width=6, height=6, max_steps=15))
    check_env_specs(env)
    assert (
        env.rollout(20)["next", "observation"].shape[-1]
        == env.observation_spec["observation"].shape[-1]
    )


# --------------------------------------------------------------------------- BenchMARL
#: The abstract methods of BenchMARL 1.5's ``TaskClass`` (benchmarl/environments/common.py).
BENCHMARL_ABSTRACT = ("get_env_fun", "supports_continuous_actions", "supports_discrete_actions",
                      "max_steps", "has_render", "group_map", "observation_spec", "info_spec",
                      "state_spec", "action_spec", "action_mask_spec", "env_name")  # fmt: skip


def test_benchmarl_task_class_serves_benchmarls_api():
    from swarmq_torch.envs.benchmarl import FormationTaskClass

    task = FormationTaskClass("formation", {"world": {"width": 6, "height": 6, "agents": 2,
                                                      "roi_size": 3, "base_size": 3},
                                            "max_steps": 15})  # fmt: skip
    assert all(callable(getattr(task, m)) for m in BENCHMARL_ABSTRACT)
    env = task.get_env_fun(num_envs=3, continuous_actions=False, seed=0, device="cpu")()
    assert task.supports_discrete_actions() and not task.supports_continuous_actions()
    assert task.max_steps(env) == 15 and task.group_map(env) == {"agents": ["agent_0", "agent_1"]}
    obs = task.observation_spec(env)
    assert list(obs.keys(True, True)) == [("agents", "observation")] and obs["agents"].shape == (2,)
    assert task.action_spec(env)["agents", "action"].shape == (2,)
    assert task.state_spec(env)["state"].shape == (6,)
    assert task.action_mask_spec(env)["agents", "action_mask"].shape == (2, 4)
    assert task.info_spec(env) is None
    # What BenchMARL does with them: a reward-summed env, model inputs read from the spec's keys.
    env = TransformedEnv(env, task.get_reward_sum_transform(env))
    td = env.rollout(20, break_when_any_done=False)
    for spec in (obs, task.state_spec(env), task.action_mask_spec(env)):
        for key in spec.keys(True, True):
            assert spec[key].shape == td[key].shape[2:]
    with pytest.raises(ValueError, match="^continuous_actions: "):
        task.get_env_fun(num_envs=1, continuous_actions=True, seed=0, device="cpu")


def test_benchmarl_task_config_is_checked():
    from swarmq_torch.envs.benchmarl import FormationTaskClass

    with pytest.raises(ValueError, match="max_steps"):
        FormationTaskClass("formation", {"max_steps": -3})


# --------------------------------------------------------------------------- the recipe script
def recipe(*args, timeout=600):
    cmd = [sys.executable, str(ROOT / "scripts" / "torchrl_dqn.py"), *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)


def test_the_torchrl_recipe_runs_without_warnings(tmp_path):
    out = tmp_path / "dqn.json"
    p = recipe("--frames", "1600", "--eps-frames", "800", "--out", str(out))
    assert p.returncode == 0, p.stderr[-3000:]
    assert "Warning" not in p.stderr and "warn" not in p.stdout.lower()
    r = json.loads(out.read_text())
    assert 0.0 <= r["success_rate"] <= 1.0 and r["team_steps"] <= r["args"]["max_steps"]
    assert r["args"]["threads"] == 1


@pytest.fixture(scope="module")
def recipe_module():
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        "torchrl_dqn", ROOT / "scripts" / "torchrl_dqn.py"
    )
    mod = importlib.util.module_from_spec(spec)
    sys.modules["torchrl_dqn"] = mod  # dataclasses look the module up while building Args
    spec.loader.exec_module(mod)
    yield mod
    del sys.modules["torchrl_dqn"]


def test_the_recipe_help_documents_every_option_and_imports_the_builders(recipe_module):
    import dataclasses

    mod = recipe_module
    text = mod.parser().format_help()
    for f in dataclasses.fields(mod.Args):
        assert f"--{f.name.replace('_', '-')}" in text, f.name
    assert text.count("(default:") == len(dataclasses.fields(mod.Args))
    assert "--eval-episodes" not in text and "--threads" in text
    from swarmq_torch.learn.deep import networks, run

    assert mod.make_loss is run.make_loss and mod.policy_modules is networks.policy_modules


@pytest.mark.parametrize(
    "kw,flag", [({"frames": 1000}, "--frames"), ({"num_envs": 7}, "--frames-per-batch"),
                ({"agents": 0}, "--agents")],
)  # fmt: skip
def test_the_recipe_refuses_arguments_it_cannot_use(recipe_module, kw, flag):
    with pytest.raises(SystemExit, match=f"^{flag}: "):
        recipe_module.check(recipe_module.Args(**kw))


@pytest.mark.slow
def test_the_torchrl_recipe_learns(tmp_path):
    out = tmp_path / "dqn.json"
    p = recipe("--out", str(out), timeout=900)
    assert p.returncode == 0, p.stderr[-3000:]
    assert json.loads(out.read_text())["success_rate"] >= 0.9
