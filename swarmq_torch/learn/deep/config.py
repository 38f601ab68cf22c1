"""``DQNConfig``: one deep run (``dqn``, ``dqn-shared``, ``dqn-sie``) on a distribution of maps.

It nests the same :class:`~swarmq_torch.sim.task.TaskConfig` as the tabular methods, with the deep
family's defaults: the paper's layout (50 x 50, 16 agents in a box) on a distribution of maps with 0-10
% obstacles (``task.maps``), 300-step training episodes and a view of radius 4.
"""

from __future__ import annotations

from dataclasses import dataclass

from swarmq_torch.config import (
    Bool,
    Choice,
    ConfigBase,
    ConfigError,
    FilePath,
    Float,
    Int,
    Nested,
    checked,
    validate_fields,
)
from swarmq_torch.config import err as _err
from swarmq_torch.learn.config import RunConfig, task_field
from swarmq_torch.sim.dynamics import RewardScheme
from swarmq_torch.sim.maps import FamilyNames, MapDistribution
from swarmq_torch.sim.task import TaskConfig


@dataclass(frozen=True)
class DeepSpec:
    """What a deep method is: one network for all agents or one each, and its sharing rule."""

    shared: bool
    #: none | distill (every ``distill_every`` episodes, each network regressed toward the max)
    sharing: str
    #: The TD target's next value: own (the agent's own target network) | max (the element-wise
    #: max over every agent's target network, Eq. 6 applied before the update, as in the table)
    target: str = "own"
    #: What each network learns from: own (its own agent's transitions) | all (every agent's, as
    #: in SEAC's shared experience: K times the samples and the arithmetic of ``own``)
    experience: str = "own"
    #: When a ``max`` target starts: start (the first update) | floor (once epsilon has reached its
    #: floor, ``frames >= eps_frames``; before it, the agent's own target network). The floor
    #: form asks whether the max's optimism costs while the values are still unsettled.
    max_from: str = "start"

    def pools(self, frames: int, eps_frames: int) -> bool:
        """Whether the TD target takes the max over the agents' target networks after ``frames``."""
        return self.target == "max" and (self.max_from == "start" or frames >= eps_frames)

    @property
    def fused_only(self) -> bool:
        """Whether the rule exists in the fused loop only (TorchRL's ``DQNLoss`` has no form of it)."""
        return self.target != "own" or self.experience != "own"


DEEP_SPECS = {
    "dqn": DeepSpec(shared=False, sharing="none"),
    "dqn-shared": DeepSpec(shared=True, sharing="none"),
    "dqn-sie-distill": DeepSpec(shared=False, sharing="distill"),
    "dqn-sie-target": DeepSpec(shared=False, sharing="none", target="max"),
    "dqn-se": DeepSpec(shared=False, sharing="none", experience="all"),
    "dqn-se-max": DeepSpec(shared=False, sharing="none", target="max", experience="all"),
    "dqn-se-max-late": DeepSpec(
        shared=False, sharing="none", target="max", experience="all", max_from="floor"
    ),
}
#: ``dqn-sie``, the default knowledge-sharing method, is the rule the sharing study chose
#: (docs/dqn.md, "The sharing study"); the others keep their own names.
SIE_RULE = "dqn-se-max"
DEEP_SPECS["dqn-sie"] = DEEP_SPECS[SIE_RULE]
DQN_METHODS = tuple(DEEP_SPECS)
#: The version of the method names a config is written with (``DQNConfig.method_names``), and the
#: names of version 1 (before 2026-12-21) that mean another rule now.
METHOD_NAMES = 2
NAMES_V1 = {"dqn-sie": "dqn-sie-distill"}


def read_saved(d):
    """A deep run's saved config (config.json, a checkpoint's) as it was meant: one written before
    ``method_names`` existed names its methods by version 1 (``NAMES_V1``)."""
    if not isinstance(d, dict) or "method_names" in d:
        return d
    m = d.get("method")
    return {**d, "method": NAMES_V1.get(m, m), "method_names": METHOD_NAMES}


#: The reward scheme of the deep methods (``task.rewards`` overrides it): a step cost gives the dense
#: signal, and the team bonus is not used.
DQN_REWARDS = {"target": 10.0, "collision": -1.0, "roi": 0.0, "step": -0.1, "bonus": "none"}

#: Renamed since earlier versions (old key -> new key); ``task.*`` keys were top-level fields then.
DEEP_RENAMED = {
    "eps_start": "eps0",
    "eps_end": "eps_min",
    "checkpoint_every": "checkpoint_frames",
    "share_batch": "distill_batch",
    "share_steps": "distill_steps",
    "share_lr": "distill_lr",
    "max_steps": "task.max_steps",
    "rewards": "task.rewards",
    "agent_blocking": "task.agent_blocking",
    "view_radius": "task.view_radius",
    "maps.width": "task.world.width",
    "maps.height": "task.world.height",
    "maps.agents": "task.world.agents",
    "maps.formation": "task.world.formation",
    "maps": "task.maps",
}
#: Old keys whose meaning changed: refused with what to write instead.
DEEP_RETIRED = {
    "share_period": "renamed distill_every, which counts the episodes of all worlds together "
    "(distill_every = the old share_period x num_envs)",
}


@dataclass
class MixConfig(ConfigBase):
    """A second training pool, of another agent count (and map family or size), that the run's
    networks train on beside the task's own pool: its worlds are stepped and replayed beside the
    task's, and every gradient step takes a batch of each (docs/dqn.md, "Training on both agent
    counts in one run"). Each field left at None is the run's own."""

    agents: int = checked(0, Int(0, 4096))
    """K2, the agents of the second pool's worlds; 0: no second pool (every recorded run)."""
    families: str | None = checked(None, FamilyNames(optional=True))
    """The second pool's map families (``task.maps.families``'s form); None: the task's."""
    width: int | None = checked(None, Int(1, 4096, optional=True))
    """The second pool's grid width (``task.world.width``); None: the task's."""
    height: int | None = checked(None, Int(1, 4096, optional=True))
    """The second pool's grid height; None: the task's."""
    roi_size: int | None = checked(None, Int(1, 4096, optional=True))
    """The second pool's ROI side (``task.world.roi_size``); None: the task's."""
    base_size: int | None = checked(None, Int(1, 4096, optional=True))
    """The second pool's base side; None: the task's."""
    num_envs: int | None = checked(None, Int(1, 4096, optional=True))
    """Worlds of the second pool stepped together; None: ``num_envs * K / K2``, so both pools
    give the same agent transitions per collection."""
    batch_size: int | None = checked(None, Int(1, optional=True))
    """World transitions of the second pool's replay in each gradient step; None:
    ``batch_size * K / K2`` (the same agent rows as the task's batch)."""
    buffer_size: int | None = checked(None, Int(1, optional=True))
    """The second pool's replay capacity in world transitions; None: ``buffer_size * K / K2``."""

    def __post_init__(self) -> None:
        validate_fields(self)


def deep_task() -> TaskConfig:
    """The deep family's default task."""
    return TaskConfig(maps=MapDistribution(), max_steps=300, view_radius=4)


@dataclass
class DQNConfig(RunConfig):
    """One deep run. Defaults: the paper's layout (50 x 50, 16 agents) on 0-10 % obstacles, sized to
    train in under 30 minutes on a 2-core CPU (docs/dqn.md)."""

    RENAMED = DEEP_RENAMED
    RETIRED = DEEP_RETIRED

    method: str = checked("dqn-shared", Choice(choices=DQN_METHODS))
    """dqn (independent networks) | dqn-shared (one network) | dqn-sie (independent networks with
    knowledge sharing: the study's rule, SIE_RULE) | dqn-sie-distill | dqn-sie-target | dqn-se |
    dqn-se-max | dqn-se-max-late (the sharing rules of docs/dqn.md)."""
    method_names: int = checked(METHOD_NAMES, Int(METHOD_NAMES, METHOD_NAMES))
    """The version of the method names (2 since 2026-12-21, when dqn-sie became the study's rule
    and the distillation rule dqn-sie-distill); a saved run config without it reads by version 1."""
    task: TaskConfig = task_field(deep_task)
    """The task: by default the paper's layout on a distribution of maps (``task.maps``), 300-step
    training episodes, the local view of radius 4."""
    frames: int = checked(1_000_000, Int(1))
    """World steps to collect (each holds K agent-steps)."""
    num_envs: int = checked(32, Int(1, 4096))
    """Worlds stepped together (the env's batch)."""
    steps_per_batch: int = checked(8, Int(1))
    """Env steps per collection; a batch holds num_envs * steps_per_batch frames."""
    updates_per_batch: int = checked(4, Int(1))
    """Gradient steps after each collection."""
    batch_size: int = checked(64, Int(1))
    """World transitions per gradient step (times K agent samples)."""
    buffer_size: int = checked(10_000, Int(1))
    """Replay capacity in world transitions."""
    learning_starts: int = checked(2_000, Int(0))
    """Frames collected before the first gradient step."""
    lr: float = checked(5e-4, Float(0.0, 1.0, lo_open=True))
    """Adam learning rate."""
    gamma: float = checked(0.98, Float(0.0, 1.0))
    """Discount (the tabular methods use the paper's 0.9; over 90-step paths it leaves a signal of
    0.9**90 ~ 1e-4, too small for a network to rank actions by)."""
    loss_function: str = checked("smooth_l1", Choice(choices=("l2", "smooth_l1")))
    """DQNLoss's distance between prediction and target."""
    double_dqn: bool = checked(True, Bool())
    """Double DQN: the online network picks the next action, the target network values it."""
    action_mask: bool = checked(False, Bool())
    """Act, greedily and when exploring, only among the env's legal actions (``("agents",
    "action_mask")``: no move into a wall or off the grid; stay is always legal in the moving task),
    and take the TD target's max over the next state's legal actions (TorchRL's ``action_mask_key``
    of ``QValueModule`` and ``EGreedyModule``). Evaluation acts masked too. False: every action."""
    path_prior: float = checked(0.0, Float(0.0, 1e3))
    """xi, a fixed prior on the target path (``task.target_path``): the agents act by
    ``argmax_a Q(o, a) + xi * target_step(o)[a]`` (greedily, and when exploring whenever epsilon
    draws no random action), as heuristically accelerated Q-learning does (Bianchi et al. 2008);
    docs/dqn.md. 0: none."""
    path_prior_in: str = checked("acting", Choice(choices=("acting", "values")))
    """acting: the prior biases the choice of action only; Q is learned by the plain TD rule (HAQL)
    | values: the prior is part of the values, in the TD target and the loss too (the network
    learns ``Q - xi * target_step``: a skip connection of fixed weight)."""
    max_weight: float = checked(1.0, Float(0.0, 1.0))
    """lambda, the weight of Eq. 6's max in the TD target of a method with the max and shared
    experience (dqn-sie, dqn-se-max, dqn-se-max-late): network ``m``'s next value is ``(1 -
    lambda) * v_m + lambda * v_max``, ``v_m`` its own double-DQN value (dqn-se's) and ``v_max``
    the max over the networks' (the action picked by the max over the online ones). 1: the max
    alone (every recorded run); 0: dqn-se's target (docs/dqn.md, "The weight of the max")."""
    loop_escape: float = checked(0.0, Float(0.0, 1e3))
    """The loop escape in training (``swarmq evaluate --loop-escape`` is its evaluation form): an
    agent back on a cell it left ``n`` times in its last ``task.revisit_window`` moves acts with the
    path prior at ``path_prior * (1 + loop_escape * n)``. It shapes the behaviour only (the prior is
    in acting), in the fused loop; the run's own held-out check and ``swarmq evaluate`` act without
    it unless asked. 0: off."""
    target_update: str = checked("soft", Choice(choices=("soft", "hard")))
    """SoftUpdate (every gradient step, rate tau) | HardUpdate (a copy every hard_update_every)."""
    tau: float = checked(0.005, Float(0.0, 1.0, lo_open=True))
    """Soft target update rate."""
    hard_update_every: int = checked(500, Int(1))
    """Gradient steps between hard target copies."""
    grad_clip: float = checked(10.0, Float(0.0, 1e9, lo_open=True))
    """Gradient norm clip."""
    eps0: float = checked(1.0, Float(0.0, 1.0))
    """Initial exploration rate (epsilon_0)."""
    eps_min: float = checked(0.05, Float(0.0, 1.0))
    """Final exploration rate."""
    eps_frames: int = checked(400_000, Int(1))
    """Frames over which epsilon falls linearly from eps0 to eps_min."""
    networks: int = checked(0, Int(0, 65536))
    """N, the per-agent value networks of a method with one per agent (every method but
    dqn-shared), cycled over the ``K`` agents: agent ``k`` acts with network ``k mod N`` and its
    transitions train that network (with shared experience, every network trains on all of them
    anyway). ``N`` must divide ``task.world.agents``; evaluation on maps of another agent count
    cycles the same way. 0: one network per agent (``N = K``; every recorded run). docs/dqn.md,
    "Training on 64 agents"."""
    init_from: str | None = checked(None, FilePath(optional=True))
    """A deep run folder whose trained value network this run starts from: a warm start (for
    example on another map family or agent count). The online and the target network take its
    weights; the optimiser, the replay and the counters start fresh. Its networks must be this
    run's: one shared network, or the same number of per-agent ones (``networks``), of the same
    observation size, ``hidden``, ``depth`` and actions (refused, naming the field; what the
    observation's features mean is the user's to keep). Read when the run starts, not on resume
    (the run's checkpoint holds its weights); ``run.json`` names the run (``initialised_from``).
    None: a fresh network (docs/dqn.md, "Training on both agent counts")."""
    mix: MixConfig = checked(check=Nested(MixConfig, "mix fields", default=MixConfig),
                             factory=MixConfig)  # fmt: skip
    """A second training pool of another agent count (``mix.agents``, with its map family and
    size), trained on by the same networks in the same run (``MixConfig``; the fused loop, kind
    form). Default: none."""
    hidden: int = checked(128, Int(1, 65536))
    """Units per hidden layer."""
    depth: int = checked(2, Int(1, 16))
    """Hidden layers."""
    eval_max_steps: int = checked(1000, Int(1))
    """Step limit of a greedy evaluation episode (the paper's 1000)."""
    shaping: float = checked(0.1, Float(0.0, 1e3))
    """Potential-based shaping (Ng et al. 1999) of the training reward: ``shaping * (gamma * phi(s')
    - phi(s))`` with ``phi`` minus the BFS distance of the agent to the nearest free target, 0 once
    on a target (kind=move: to its own slot of the current stage); it keeps the optimal policies.
    0: none. Training only: evaluation never reads it."""
    prioritized: bool = checked(False, Bool())
    """Prioritised replay (TorchRL's PrioritizedSampler; needs TorchRL's C++ segment trees)."""
    distill_every: int = checked(320, Int(1))
    """dqn-sie: episodes (of all worlds together) between two distillations toward the max."""
    distill_batch: int = checked(1024, Int(1))
    """dqn-sie: agent observations of the distilled batch (the most recent active ones in replay)."""
    distill_steps: int = checked(20, Int(1))
    """dqn-sie: Adam steps of the regression toward the max."""
    distill_lr: float = checked(1e-3, Float(0.0, 1.0, lo_open=True))
    """dqn-sie: the regression's learning rate."""
    loop: str = checked("fused", Choice(choices=("fused", "torchrl")))
    """fused: the fast path (tensors, compact replay; the same run bit for bit, tested) | torchrl:
    the plain loop of TorchRL's parts (Collector, TensorDictReplayBuffer, DQNLoss) it is measured
    against (docs/benchmarks.md)."""
    first_layer: str = checked("dense", Choice(choices=("dense", "sparse")))
    """dense: the value network's first layer as one matrix product (the torchrl loop's run, bit
    for bit) | sparse: on each input's nonzero entries only (the local view is 90-95 % zeros):
    the same maths in another float32 rounding, so another run, reproducible on any CPU; the fused
    loop on CPU only, in training (evaluation runs the dense module on the same weights;
    docs/benchmarks.md, "The sparse first layer")."""
    precision: str = checked("float32", Choice(choices=("float32", "bfloat16")))
    """float32: every layer in float32 (the torchrl loop's run, bit for bit) | bfloat16: the fused
    loop's hidden layers (acting and the TD loss) in bfloat16 on float32 weights, the output layer
    in float32 (with first_layer='sparse', whose kernel is float32, the layers after the first):
    another rounding, so another run, reproducible bit for bit on one machine; its products
    about 2.2 x faster on a CPU with bfloat16 instructions (this project's, AVX512-BF16;
    scripts/bf16_products.py; on one without them torch emulates the type: not measured here).
    Evaluation runs the float32 module on the same weights (docs/benchmarks.md, "bfloat16 hidden
    layers")."""
    collector: str = checked(
        "single", Choice(choices=("single", "multi-sync", "multi-async", "ray"))
    )
    """The torchrl loop's collection: single (one Collector in this process) | multi-sync |
    multi-async (TorchRL's MultiSyncCollector / MultiAsyncCollector over collector_workers
    processes) | ray (TorchRL's RayCollector, on a Ray cluster: ray.init's default, or RAY_ADDRESS).
    Each worker steps num_envs / collector_workers worlds with its own seed (seed + 1 + worker), so a
    run with workers is not the single-process run, and its resume restarts the workers' episodes
    (docs/dqn.md)."""
    collector_workers: int = checked(2, Int(1, 64))
    """Processes (or Ray actors) of a multi-process collector."""
    compile: bool = checked(False, Bool())
    """torch.compile the collector's policy (the torchrl loop; docs/dqn.md has the measurement)."""
    checkpoint_frames: int = checked(100_000, Int(1))
    """Frames between checkpoints (and one at the start and at the end)."""
    eval_maps: int = checked(100, Int(0, 100_000))
    """Held-out maps evaluated greedily at the end of training (summary.json; 0: none)."""
    log_seconds: float = checked(30.0, Float(0.0, 1e9))
    """Seconds between progress lines."""

    def _check_loop_escape(self) -> None:
        """``loop_escape`` > 0 needs what it grows and what it counts; errors name the field."""
        if not self.path_prior or self.path_prior_in != "acting":
            raise _err("loop_escape", "grows the path prior in acting; give path_prior > 0 with "
                                      "path_prior_in='acting'")  # fmt: skip
        if self.loop != "fused":
            raise _err("loop_escape", "in training runs in the fused loop (loop='fused')")
        if self.task.kind != "form" or not self.task.revisit_window:
            raise _err("loop_escape", "counts an agent's returns over task.revisit_window moves "
                                      "(kind=form); give task.revisit_window > 0 too")  # fmt: skip

    def _check_max_weight(self) -> None:
        """A ``max_weight`` below 1 blends a max that the method has; errors name the field."""
        spec = self.spec
        if spec.target != "max" or spec.experience != "all":
            raise _err("max_weight", f"{self.max_weight} weighs the max of a method with the max "
                                     "and shared experience (dqn-sie, dqn-se-max, "
                                     f"dqn-se-max-late); method {self.method!r} has none")  # fmt: skip

    def _check_networks(self) -> None:
        """``networks`` cycles per-agent networks over the agents; errors name the field."""
        K = self.task.world.agents
        if self.spec.shared:
            raise _err("networks", f"{self.networks} per-agent networks; method {self.method!r} "
                                   "has one network for all its agents")  # fmt: skip
        if K % self.networks:
            raise _err("networks", f"{self.networks} networks do not cycle evenly over the "
                                   f"task's {K} agents (task.world.agents); give a divisor "
                                   f"of {K}")  # fmt: skip

    def mix_task(self) -> TaskConfig:
        """The task of the second pool (``mix``): the task with ``mix``'s world and families."""
        m = self.mix
        over = {"world.agents": m.agents}
        for name in ("width", "height", "roi_size", "base_size"):
            if getattr(m, name) is not None:
                over[f"world.{name}"] = getattr(m, name)
        if m.families is not None:
            over["maps.families"] = m.families
        try:
            return self.task.replace(over)
        except ConfigError as e:
            raise _err("mix", f"its task does not build ({e})") from None

    def mix_counts(self) -> tuple[int, int, int]:
        """``(num_envs, batch_size, buffer_size)`` of the second pool (``mix``): its own, or the
        task's scaled by ``K / K2`` (refused, naming the field, where that is no whole number)."""
        m, K = self.mix, self.task.world.agents
        out = []
        for name in ("num_envs", "batch_size", "buffer_size"):
            mine = getattr(m, name)
            if mine is None:
                whole = getattr(self, name) * K
                if whole % m.agents or whole < m.agents:
                    raise _err(f"mix.{name}", f"{name}={getattr(self, name)} x {K} agents is no "
                                              f"whole number of worlds of {m.agents} agents; "
                                              f"give mix.{name}")  # fmt: skip
                mine = whole // m.agents
            out.append(mine)
        if out[2] < out[1]:
            raise _err("mix.buffer_size", f"{out[2]} world transitions cannot fill a batch of "
                                          f"mix.batch_size={out[1]}")  # fmt: skip
        return out[0], out[1], out[2]

    def _check_mix(self) -> None:
        """A second pool (``mix``) runs in the fused loop on the task's networks; errors name
        the field."""
        K2 = self.mix.agents
        if self.loop != "fused":
            raise _err("mix", "a second training pool runs in the fused loop (loop='fused')")
        if self.task.kind != "form":
            raise _err("mix", "a second training pool is for kind=form")
        if self.spec.sharing == "distill":
            raise _err("mix", f"method {self.method!r} distils on its own replay only; a second "
                              "pool is for the methods that share in the TD loss")  # fmt: skip
        N = self.networks or self.task.world.agents
        if not self.spec.shared and K2 % N:
            raise _err("mix.agents", f"{K2} agents do not cycle evenly over the run's {N} "
                                     "per-agent networks (networks, or task.world.agents)")  # fmt: skip
        self.mix_task()
        self.mix_counts()

    def _check_precision(self) -> None:
        """A ``precision`` below float32 runs where its products are written; errors name it."""
        if self.loop != "fused":
            raise _err("precision", f"{self.precision} hidden layers run in the fused loop "
                                    "(loop='fused'); TorchRL's MultiAgentMLP runs its "
                                    "parameters' float32")  # fmt: skip

    def __post_init__(self) -> None:
        validate_fields(self)
        if self.task.maps is None:
            raise _err("task.maps", "a deep method trains on a distribution of maps; give one")
        if self.task.give_way:
            # In training it shapes the behaviour only: the TD target's next action is chosen
            # among the moves the walls allow (a replayed transition keeps no waiting counts), and
            # TorchRL's loss would read the stored mask, give-way included.
            if not self.action_mask:
                raise _err("task.give_way", "acts through the env's action mask; give "
                                            "action_mask=true too")  # fmt: skip
            if self.loop != "fused":
                raise _err("task.give_way", "in training runs in the fused loop (loop='fused'), "
                                            "whose TD target reads the walls' mask only")  # fmt: skip
        if self.loop_escape:
            self._check_loop_escape()
        if self.eps_min > self.eps0:
            raise _err("eps_min", f"eps_min={self.eps_min} is above eps0={self.eps0}")
        if self.buffer_size < self.batch_size:
            raise _err("buffer_size", f"{self.buffer_size} world transitions cannot fill a batch of "
                                      f"batch_size={self.batch_size}: no update would be made")  # fmt: skip
        if self.learning_starts >= self.frames:
            raise _err("learning_starts", f"{self.learning_starts} frames before the first update, "
                                          f"but the run collects frames={self.frames}: no update "
                                          "would be made")  # fmt: skip
        if self.path_prior and not self.task.target_path:
            raise _err("path_prior", "the prior is on the target path; set task.target_path=true")
        if self.loop == "torchrl" and self.spec.fused_only:
            raise _err("loop", f"method {self.method!r} shares in the TD loss, which the fused "
                               "loop computes (loop='fused'); TorchRL's DQNLoss has no form of it")  # fmt: skip
        if self.first_layer == "sparse":
            if self.loop != "fused":
                raise _err("first_layer", "the sparse first layer runs in the fused loop "
                                          "(loop='fused'); TorchRL's MultiAgentMLP is dense")  # fmt: skip
            if not self.device.startswith("cpu"):
                raise _err("first_layer", f"the sparse first layer is a CPU kernel; on "
                                          f"device={self.device!r} use first_layer='dense'")  # fmt: skip
        if self.precision != "float32":
            self._check_precision()
        if self.max_weight != 1.0:
            self._check_max_weight()
        if self.networks:
            self._check_networks()
        if self.mix.agents:
            self._check_mix()
        if self.prioritized:
            _check_prioritized()
            if self.loop == "fused":
                raise _err("loop", "prioritized replay runs in the torchrl loop (loop='torchrl')")
        if self.collector != "single":
            if self.loop == "fused":
                raise _err("collector", f"{self.collector!r} collection runs in the torchrl loop "
                                        "(loop='torchrl')")  # fmt: skip
            if self.num_envs % self.collector_workers:
                raise _err("collector_workers", f"num_envs={self.num_envs} does not split evenly "
                                                f"over {self.collector_workers} workers")  # fmt: skip

    def base_rewards(self) -> RewardScheme:
        return RewardScheme(**DQN_REWARDS)

    @property
    def spec(self) -> DeepSpec:
        return DEEP_SPECS[self.method]


def _check_prioritized() -> None:
    try:
        from torchrl.data import PrioritizedSampler

        PrioritizedSampler(8, 0.6, 0.4)
    except RuntimeError as e:
        raise _err(
            "prioritized", f"TorchRL's prioritised sampler is not usable here ({e})"
        ) from None
