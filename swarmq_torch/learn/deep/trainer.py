"""The deep family in the run lifecycle: the loop of :mod:`~swarmq_torch.learn.deep.loop`, its
checkpoint payload (checked before anything of it is used), the held-out evaluation at the end, and
the evaluation of a run folder on other maps (``swarmq evaluate``)."""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass

import torch

from swarmq_torch.config import err as _err
from swarmq_torch.learn.deep.config import DQNConfig
from swarmq_torch.learn.deep.loop import iterations
from swarmq_torch.learn.deep.networks import cycle_networks, greedy_policy
from swarmq_torch.learn.deep.run import DeepRun
from swarmq_torch.learn.seam import POOLS
from swarmq_torch.sim.maps import group_by_shape, heldout_seed, pool_seed
from swarmq_torch.sim.metrics import summarise
from swarmq_torch.sim.moving import MOVE_MAP_FIELDS, MoveConfig, pool_worlds
from swarmq_torch.sim.world import worlds_hash

#: Training episodes the progress line and the summary average over.
RECENT = 200


@dataclass
class DeepResult:
    """What a deep run returns: its config, summary, the trained value network and the run."""

    config: DQNConfig
    summary_dict: dict
    value: torch.nn.Module
    run: DeepRun

    def summary(self) -> dict:
        return self.summary_dict

    def summary_lines(self) -> list[str]:
        """The summary as ``swarmq train`` prints it."""
        s = self.summary_dict
        line = (f"{s['method']}: {s['frames']} frames, {s['updates']} updates, "
                f"{s['train_episodes']} episodes")  # fmt: skip
        h = s.get("heldout") or {}
        if h and self.config.task.kind == "move":
            line += (f"; held-out ({h['n_maps']} maps): success {h['success_rate']['mean']:.3f}, "
                     f"makespan {h['makespan']['mean']:.1f}, deviation per step "
                     f"{h['formation_deviation']['mean']:.3f}")  # fmt: skip
        elif h:
            line += (f"; held-out ({h['n_maps']} maps): success {h['success_rate']['mean']:.3f}, "
                     f"team steps {h['team_steps']['mean']:.1f} (lower bound "
                     f"{h['lower_bound']['mean']:.1f})")  # fmt: skip
        return [line]

    def tables(self) -> dict[str, tuple[list, list]]:
        head = ["episode", "frames", "world", "team_steps", "success", "on_targets"]
        c = self.run.counters
        out = {"episodes.csv": (head, [[i, *e] for i, e in enumerate(c.episodes)])}
        if self.run.mix is not None:  # the second pool's (DQNConfig.mix), in its own frames
            out["mix_episodes.csv"] = (head, [[i, *e] for i, e in enumerate(c.mix_episodes)])
        return out

    def curve(self) -> dict | None:
        ep = self.run.counters.episodes
        if len(ep) < 2:
            return None
        ts = torch.tensor([e[2] for e in ep], dtype=torch.float64)
        cfg = self.config
        return {
            "curves": {cfg.method: ts[None]},
            "smooth": 200,
            "title": f"{cfg.method}, K={self.run.K}: training episodes (exploring), "
            f"limit {cfg.task.max_steps}",
            "xlabel": "training episode (all worlds, in order of ending)",
        }


class DeepTrainer:
    """One deep run under the lifecycle (the state is fresh once built; ``iterate`` is the loop)."""

    unit = "frames"

    def __init__(self, cfg: DQNConfig):
        if cfg.device != "cpu" and not torch.cuda.is_available():
            raise _err("device", f"{cfg.device!r} requested but CUDA is not available")
        self.cfg = cfg
        self.t0 = time.perf_counter()
        self.run = DeepRun(cfg)
        self.log_seconds = cfg.log_seconds
        self.parts: dict = {"build": time.perf_counter() - self.t0}

    def start_from(self, d: dict, saved: DQNConfig, where: str) -> None:
        """``DQNConfig.init_from``: the run starts from the trained value network of another deep
        run's checkpoint payload ``d`` (its config ``saved``), refused, naming the field, where its
        networks are not this run's."""
        cfg, run = self.cfg, self.run
        src = LoadedPolicy.from_payload(saved, d, None, where)
        mine = "one shared network" if cfg.spec.shared else f"{run.n_networks} per-agent networks"
        theirs = ("one shared network" if saved.spec.shared
                  else f"{src.n_agents} per-agent networks")  # fmt: skip
        if mine != theirs:
            raise _err("init_from", f"{where}: a {saved.method} run of {theirs}; this "
                                    f"{cfg.method} run has {mine}")  # fmt: skip
        try:
            run.start_from(src.weights)
        except ValueError as e:
            raise _err("init_from", f"{where}: {e}") from None

    @staticmethod
    def saved_done(payload: dict, where: str) -> int:
        """Frames a checkpoint's run has done (before validation)."""
        from swarmq_torch.learn.deep.run import Counters

        try:
            return Counters.from_json(payload["counters"]).frames
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"{where}: its counters do not read ({e})") from None

    def close(self) -> None:
        self.run.close()

    @property
    def total(self) -> int:
        return self.cfg.frames

    def done(self) -> int:
        return self.run.counters.frames

    def start(self, should_stop) -> None:
        """Nothing to do: a deep run starts from the state it was built with."""

    def iterate(self):
        # The collector never runs dry, so a run resumed from its last checkpoint (a kill while its
        # outputs were written, or a finished run) must not start another batch.
        if self.done() < self.total:
            yield from iterations(self.run)

    def status(self) -> str:
        r = recent(self.run)
        losses = self.run.counters.losses[-50:]
        loss = sum(losses) / max(len(losses), 1)
        line = (f"eps {float(self.run.egreedy.eps):.3f} loss {loss:.4f} team steps "
                f"{r['team_steps']:.1f} success {r['success']:.2f}")  # fmt: skip
        if self.run.mix is not None:  # the second pool's recent success (DQNConfig.mix)
            m = recent(self.run, episodes=self.run.counters.mix_episodes)
            line += f"; K={self.run.mix.K} success {m['success']:.2f}"
        return line

    def state_dict(self) -> dict:
        d = {**self.run.state_dict(), "pool_hash": worlds_hash(pool_worlds(self.run.worlds))}
        if self.run.mix is not None:
            d["mix_pool_hash"] = worlds_hash(pool_worlds(self.run.mix.worlds))
        return d

    def load_state_dict(self, d: dict, saved: DQNConfig, where: str) -> None:
        """Restore a checkpoint's payload, checked first: the training pool its config builds, every
        float finite, the networks, replay and env state of this run's shapes."""
        if d.get("pool_hash") != worlds_hash(pool_worlds(self.run.worlds)):
            raise ValueError(f"{where}: its training maps differ from the ones its config builds "
                             "(an edited config?)")  # fmt: skip
        mix = self.run.mix
        if mix is not None and d.get("mix_pool_hash") != worlds_hash(pool_worlds(mix.worlds)):
            raise ValueError(f"{where}: its second pool's training maps (mix) differ from the "
                             "ones its config builds")  # fmt: skip
        _check_finite(d, where)
        try:
            self.run.load_state_dict(d)
        except ValueError as e:
            raise ValueError(f"{where}: {e}") from None
        env = self.run.env
        self.run.replay.check(self.run.K, env.obs_size, where, env.n_actions)

    def log_rows(self, lo: int, hi: int):
        """``(tag, value, frame)`` of the training episodes that ended in frames ``(lo, hi]``, and
        the exploration rate and mean loss at ``hi``."""
        for f, _b, steps, ok, on in self.run.counters.episodes:
            if lo < f <= hi:
                yield "train/team_steps", float(steps), f
                yield "train/success", float(ok), f
                yield "train/on_targets", float(on), f
        yield "train/epsilon", float(self.run.egreedy.eps), hi
        losses = self.run.counters.losses[-50:]
        if losses:
            yield "train/loss", sum(losses) / len(losses), hi

    def finish(self, evaluate_now: bool = True) -> DeepResult:
        run, cfg, c = self.run, self.cfg, self.run.counters
        ev = {}
        if evaluate_now and cfg.eval_maps:
            t = time.perf_counter()
            maps = cfg.task.map_set("heldout", cfg.eval_maps)
            task = eval_task(cfg)
            rows = greedy_rows(run.policy, maps, task, run.device)
            ev = {"maps": "heldout", "n_maps": cfg.eval_maps, **summarise(rows, task.metrics),
                  "seconds": time.perf_counter() - t}  # fmt: skip
        K = run.K
        summary = {
            "method": cfg.method,
            "agents": K,
            "frames": c.frames,
            "agent_steps": c.frames * K,
            "updates": c.updates,
            "train_episodes": len(c.episodes),
            "recent_training": recent(run),
            "collect_seconds": c.collect_seconds,
            "learn_seconds": c.learn_seconds,
            "collection_agent_steps_per_second": c.frames * K / max(c.collect_seconds, 1e-9),
            "updates_per_second": c.updates / max(c.learn_seconds, 1e-9),
            "wall_seconds_this_session": time.perf_counter() - self.t0,
            "shares": len(c.shares),
            "last_share": c.shares[-1] if c.shares else None,
            "heldout": ev,
            "timings": {"parts": self.parts},
        }
        if run.mix is not None:
            m, mix_frames = run.mix, run.mix_frames()
            summary["mix"] = {"agents": m.K, "frames": mix_frames, "agent_steps": mix_frames * m.K,
                              "train_episodes": len(c.mix_episodes),
                              "recent_training": recent(run, episodes=c.mix_episodes)}  # fmt: skip
        return DeepResult(cfg, summary, run.value, run)


def start_files(cfg: DQNConfig) -> dict[str, str]:
    """``maps.json``: the training pool's seeds and the held-out seeds of the run (written at its
    start, and checked when it is read back). For kind=move, the seeds of the maps the formation can
    cross (the others are skipped), with the move table."""
    task = cfg.task
    n_held = max(cfg.eval_maps, 100)
    d = {
        "distribution": task.maps.to_dict(),
        "world": task.world.to_dict(),
        "train_seeds": [pool_seed(task.maps, i) for i in range(task.maps.n_train)],
        "heldout_seeds": [heldout_seed(i) for i in range(n_held)],
        "heldout_density": list(task.maps.heldout_range()),
        "rule": "train seeds lie in [0, 2**31), held-out seeds in [2**31, 2**32) (sim/maps.py)",
    }
    if cfg.mix.agents:  # the second pool's maps (DQNConfig.mix)
        mix = cfg.mix_task()
        d["mix"] = {"distribution": mix.maps.to_dict(), "world": mix.world.to_dict(),
                    "train_seeds": [pool_seed(mix.maps, i) for i in range(mix.maps.n_train)]}  # fmt: skip
    if task.kind == "move":
        seeds = lambda pool: [int(w.seed) for w in pool_worlds(pool)]  # noqa: E731
        d["train_seeds"] = seeds(task.train_pool())
        d["heldout_seeds"] = seeds(task.map_set("heldout", n_held))
        d["move"] = (task.move or MoveConfig()).map_fields()
        d["rule"] += "; kind=move skips a seed whose map the formation cannot cross"
    return {"maps.json": json.dumps(d, indent=1)}


def same_start_file(name: str, saved: str, text: str) -> bool:
    """A start file read back is the one the config gives: the same text, or for ``maps.json``
    the same JSON once the saved ``move`` table is cut to the fields that make maps (a run written
    before 2026-12-16 lists the whole table, whose other fields may have grown since) and a saved
    distribution without ``families`` (written before 2026-12-21) reads as the generator's ("")."""
    if saved == text:
        return True
    try:
        a, b = json.loads(saved), json.loads(text)
    except ValueError:
        return False
    if name != "maps.json" or not isinstance(a, dict):
        return False
    if isinstance(a.get("distribution"), dict):  # written before task.maps.families existed
        a["distribution"].setdefault("families", "")
    if isinstance(a.get("move"), dict):
        a["move"] = {k: v for k, v in a["move"].items() if k in MOVE_MAP_FIELDS}
    return a == b


def recent(run: DeepRun, n: int = RECENT, episodes: list | None = None) -> dict:
    """Mean team steps, success and agents on targets of the last ``n`` training episodes (of
    ``episodes``; default the run's)."""
    ep = (run.counters.episodes if episodes is None else episodes)[-n:]
    if not ep:
        nan = float("nan")
        return {"episodes": 0, "team_steps": nan, "success": nan, "on_targets": nan}
    return {"episodes": len(ep), "team_steps": sum(e[2] for e in ep) / len(ep),
            "success": sum(e[3] for e in ep) / len(ep),
            "on_targets": sum(e[4] for e in ep) / len(ep)}  # fmt: skip


def eval_task(cfg: DQNConfig, agent_blocking: bool | None = None):
    """The task a greedy evaluation runs: the run's, with the evaluation step limit (and, if given,
    the blocking rule), and no give-way rule or revisit window: an evaluation acts with the acting
    rules its request gives (:func:`acting_task`), whatever the run trained with."""
    task = cfg.env_task()
    blocking = task.agent_blocking if agent_blocking is None else agent_blocking
    return dataclasses.replace(task, max_steps=cfg.eval_max_steps, agent_blocking=blocking,
                               give_way=0, revisit_window=0)  # fmt: skip


def greedy_rows(policy, maps, task, device, explore: bool = False, on_step=None) -> list[dict]:
    """One episode of the network policy ``policy`` on every map of ``maps`` (one shape) under
    ``task``: the env's episode metrics of the task's kind (``task.metrics``). ``on_step(env)`` is
    called after the reset and after every step."""
    if task.kind == "move":
        from swarmq_torch.envs.moving import run_episodes

        return run_episodes(NetworkMover(policy, explore), maps, task.max_steps,
                            task.agent_blocking, on_step=on_step, view_radius=task.view_radius,
                            move=task.move, device=device)  # fmt: skip
    from swarmq_torch.envs.rollout import greedy_episodes

    return greedy_episodes(policy, maps, task, device, explore=explore, on_step=on_step)


@dataclass
class NetworkMover:
    """A network policy (a TensorDict module writing ``("agents", "action")``) as a policy of the
    moving task's episodes: ``bind(env)`` acts on the env's observation."""

    policy: object
    explore: bool = False

    def bind(self, env):
        from tensordict import TensorDict
        from torchrl.envs.utils import ExplorationType, set_exploration_type

        mode = ExplorationType.RANDOM if self.explore else ExplorationType.DETERMINISTIC
        B = env.batch_size[0]

        def act(pos, t, stage):
            agents = {"observation": env.observe(), "action_mask": env.action_mask()}
            td = TensorDict({"agents": TensorDict(agents, batch_size=[B, env.n_agents])},
                            batch_size=[B], device=env.device)  # fmt: skip
            with set_exploration_type(mode):
                return self.policy(td)["agents", "action"]

        return act


@dataclass
class LoadedPolicy:
    """A deep run's trained network (from its checkpoint), as a policy for any map it can act on."""

    config: DQNConfig
    weights: dict
    n_agents: int
    run_id: str | None = None

    @classmethod
    def from_payload(cls, cfg: DQNConfig, d: dict, run_id, where: str) -> LoadedPolicy:
        weights, K0 = d.get("value"), d.get("value_agents")
        if not isinstance(weights, dict) or isinstance(K0, bool) or not isinstance(K0, int):
            raise ValueError(f"{where}: it holds no trained value network")
        _check_finite({"value": weights}, where)
        return cls(cfg, weights, K0, run_id)

    def policy(self, world, epsilon: float = 0.0, task=None, agent_networks: str = "own",
               escape: float = 0.0):  # fmt: skip
        """The greedy (or ``epsilon``-greedy) policy for maps of ``world``'s shape under ``task``
        (default: the run's evaluation task). A run with one network per agent acts on maps of
        its own agent count, or on any with ``agent_networks="cycle"`` (agent ``k`` acting with
        network ``k mod K``: :func:`cycle_networks`; the default of a run trained so,
        ``DQNConfig.networks``), ``"mean"`` or ``"max"`` (every agent acting
        on all ``K`` networks' values, pooled: :class:`~.networks.PooledNetworks`). ``escape``: the
        path prior's loop escape (:class:`~.networks.PathPrior`; ``task.revisit_window`` set)."""
        cfg, task = self.config, task or eval_task(self.config)
        world = pool_worlds([world])[0]
        K, weights, n_inputs = world.n_agents, self.weights, task.observation_size(world)
        if agent_networks in POOLS:
            if cfg.spec.shared:
                raise _err("agent_networks", f"{agent_networks} pools the networks of a run with "
                                             f"one per agent; this {cfg.method} run has one "
                                             f"network for all its agents")  # fmt: skip
            return greedy_policy(weights, cfg, n_inputs, K, epsilon, escape, agent_networks)
        if K != self.n_agents and not cfg.spec.shared:
            # A run trained with its networks cycled (DQNConfig.networks, or a second pool of
            # another agent count, DQNConfig.mix) acts the same way on any K.
            if agent_networks != "cycle" and not cfg.networks and not cfg.mix.agents:
                raise _err("maps", f"maps of {K} agents; this {cfg.method} run has one network per "
                                   f"agent for {self.n_agents} agents (dqn-shared runs take any K; "
                                   f"--agent-networks cycle gives agent k network k mod "
                                   f"{self.n_agents})")  # fmt: skip
            weights = cycle_networks(weights, self.n_agents, K)
        return greedy_policy(weights, cfg, n_inputs, K, epsilon, escape)


def evaluate_payload(cfg: DQNConfig, d: dict, request) -> tuple[list, list[dict], dict]:
    """``swarmq evaluate`` of a deep run folder: its network on the maps of ``request.maps``
    (default ``heldout``), each shape in its own env; returns ``(worlds, rows, report fields)``."""
    if request.action_mask:
        cfg = dataclasses.replace(cfg, action_mask=True)
    loaded = LoadedPolicy.from_payload(cfg, d, None, request.where)
    task = acting_task(cfg, eval_task(cfg, request.agent_blocking), request)
    maps = cfg.task.map_set(request.maps or "heldout", request.n_maps)
    worlds = pool_worlds(maps)
    rows: list[dict] = [{}] * len(worlds)
    for _shape, idx in group_by_shape(worlds).items():
        part = [maps[i] for i in idx]
        pol = loaded.policy(part[0], request.epsilon, task, request.agent_networks,
                            request.loop_escape)  # fmt: skip
        torch.manual_seed(request.seed)  # the exploration's draws (epsilon > 0)
        reps = [greedy_rows(pol, part, task, cfg.device, explore=request.epsilon > 0)
                for _ in range(request.episodes)]  # fmt: skip
        for j, i in enumerate(idx):
            rows[i] = {k: sum(r[j][k] for r in reps) / request.episodes for k in task.metrics}
    return worlds, rows, {"agent_blocking": task.agent_blocking, "epsilon": request.epsilon,
                          "action_mask": cfg.action_mask,
                          "agent_networks": request.agent_networks,
                          "loop_escape": request.loop_escape,
                          "loop_window": task.revisit_window or None,
                          "give_way": task.give_way or None}  # fmt: skip


def acting_task(cfg: DQNConfig, task, request):
    """``task`` with the env fields of ``request``'s acting rules: the revisit window of its loop
    escape (``loop_escape`` > 0; refused, naming it, for a run without a path prior or of the
    moving task) and its give-way patience (``give_way`` > 0; refused without agent blocking or
    for a run that acts without the action mask)."""
    if request.give_way:
        if task.kind != "form" or not task.agent_blocking:
            raise _err("give_way", "steps an agent aside from another under agent blocking "
                                   "(kind=form with --agent-blocking)")  # fmt: skip
        if not cfg.action_mask:
            raise _err("give_way", f"acts through the env's action mask; this {cfg.method} run "
                                   "acts without one (give --action-mask too)")  # fmt: skip
        task = dataclasses.replace(task, give_way=request.give_way)
    if not request.loop_escape:
        return task
    if not cfg.path_prior:
        raise _err("loop_escape", f"the loop escape grows the path prior; this {cfg.method} run "
                                  "has none (path_prior=0)")  # fmt: skip
    if task.kind != "form":
        raise _err("loop_escape", "is for kind=form (the moving task's env keeps no history)")
    return dataclasses.replace(task, revisit_window=request.loop_window)


def greedy_trajectory(ck, index: int, seed: int):
    """``(world, cells [T + 1, K], title)`` of the greedy episode on held-out map ``index`` (of the
    task's kind: for kind=move, the moving task's episode)."""
    if isinstance(index, bool) or not isinstance(index, int) or not 0 <= index < 100_000:
        raise _err("trial", f"the held-out map to show, in [0, 100000), got {index!r}")
    cfg = ck.config
    loaded = LoadedPolicy.from_payload(cfg, ck.payload, ck.run_id, ck.where)
    m = cfg.task.map_set("heldout", index + 1)[index]
    task = eval_task(cfg)
    policy = loaded.policy(m, 0.0, task)
    traj: list = []
    torch.manual_seed(seed)
    greedy_rows(policy, [m], task, cfg.device, on_step=lambda env: traj.append(env.pos[0].clone()))
    tr = torch.stack(traj).cpu().numpy()
    if task.kind == "move":  # drawn with the goal slots as its targets
        from swarmq_torch.envs.moving import task_world

        world = task_world(m)
    else:
        world = m
    return world, tr, f"{cfg.method} greedy episode, held-out map {index}: {len(tr) - 1} steps"


def _check_finite(d, where: str, path: str = "") -> None:
    """Every floating tensor in the nested payload ``d`` is finite."""
    if isinstance(d, torch.Tensor):
        if d.dtype.is_floating_point and d.numel() and not bool(torch.isfinite(d).all()):
            raise ValueError(f"{where}: {path or 'a tensor'} holds inf or NaN")
    elif isinstance(d, dict):
        for k, v in d.items():
            _check_finite(v, where, f"{path}.{k}" if path else str(k))
    elif isinstance(d, (list, tuple)):
        for i, v in enumerate(d):
            _check_finite(v, where, f"{path}[{i}]")
