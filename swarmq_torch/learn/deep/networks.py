"""Q-networks for the deep methods, built from TorchRL's parts, and the deep SIE sharing rule.

``value_network`` is a :class:`~torchrl.modules.MultiAgentMLP` over ``("agents", "observation")``
``[*, K, F]`` giving ``("agents", "action_value")`` ``[*, K, A]``:

* ``dqn`` and ``dqn-sie``: ``K`` independent networks (``share_params=False``; agent ``k``'s
  observations only ever pass through network ``k``);
* ``dqn-shared``: one network for every agent (``share_params=True``). Agents are interchangeable in
  this task (any agent may take any target), so the shared network gets no agent id.

``policy`` adds :class:`~torchrl.modules.QValueModule` (greedy action, its value) and ``explorer``
:class:`~torchrl.modules.EGreedyModule` (epsilon annealed linearly by ``explorer.step(frames)``).

Deep SIE (:func:`share_max`), the counterpart of Eq. 6: on a batch of recently visited observations
``o`` (every agent's), each network ``k`` is regressed toward ``Q*(o, a) = max_j Q_j(o, a)``, the
element-wise maximum over the agents' networks, by ``steps`` Adam steps on
``mean_k,o,a (Q_k(o, a) - Q*(o, a))**2`` with ``Q*`` fixed before the first step. In the table, Eq. 6
copies each agent's best-known value of a state-action pair to every agent; here the same copy is done
where a network can be written to: on observations the team has seen. What it guarantees (tested):
each network's values on the shared batch end within the regression's tolerance of ``Q*``, so at
least ``Q* - tol``. The table's "non-zero" clause (a zero entry is "never updated") has no network
counterpart: every output of a network is an estimate, so the maximum is over all of them.
"""

from __future__ import annotations

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential

from swarmq_torch.learn.deep.sparse_input import (
    every_network,
    network_major_first_layer,
    sparse_first_layer,
)
from swarmq_torch.learn.seam import agent_max, pool_agents
from swarmq_torch.sim.world import N_ACTIONS

OBS_KEY = ("agents", "observation")
VALUE_KEY = ("agents", "action_value")
ACTION_KEY = ("agents", "action")
MASK_KEY = ("agents", "action_mask")
REVISITS_KEY = ("agents", "revisits")


def value_network(n_inputs: int, n_agents: int, shared: bool, hidden: int, depth: int, device=None,
                  n_actions: int = N_ACTIONS, networks: int | None = None):  # fmt: skip
    """``[*, K, F] -> [*, K, A]`` Q-values: ``K`` MLPs (or one, ``shared``) of ``depth`` hidden layers
    of ``hidden`` units with ReLU; ``networks`` (``N``, a divisor of ``K``; None: ``K``) MLPs cycled
    over the agents (:func:`cycled_mlp`)."""
    from torchrl.modules import MultiAgentMLP

    cycled = networks is not None and networks != n_agents and not shared
    net = (cycled_mlp() if cycled else MultiAgentMLP)(
        n_agent_inputs=n_inputs,
        n_agent_outputs=n_actions,
        n_agents=networks if cycled else n_agents,
        centralised=False,
        share_params=shared,
        depth=depth,
        num_cells=hidden,
        activation_class=torch.nn.ReLU,
        device=device,
    )
    return TensorDictModule(net, in_keys=[OBS_KEY], out_keys=[VALUE_KEY])


def by_network(x: torch.Tensor, n: int) -> torch.Tensor:
    """``x [*, K, F]`` -> ``[prod(*) * K / n, n, F]``: agent ``k``'s row in network ``k mod n``'s
    slot (agents ``q * n .. q * n + n - 1`` side by side), so ``n`` per-agent networks act on
    ``K`` agents as if each group of ``n`` were a team of its own."""
    return x.reshape(-1, n, x.shape[-1])


_CYCLED = []


def cycled_mlp():
    """``CycledMLP``: a ``MultiAgentMLP`` of ``n_agents = N`` networks that takes ``[*, K, F]``
    for any ``K`` divisible by ``N``, agent ``k`` through network ``k mod N``
    (:func:`by_network`). Its parameters and their names are the plain ``MultiAgentMLP``'s, so a
    checkpoint of ``N`` networks reads the same whatever ``K`` trained them. Made on first use
    (TorchRL imports in seconds) and named in this module, so it pickles (for collector
    workers)."""
    if not _CYCLED:
        from torchrl.modules import MultiAgentMLP

        class CycledMLP(MultiAgentMLP):
            def forward(self, x: torch.Tensor) -> torch.Tensor:
                return super().forward(by_network(x, self.n_agents)).reshape(*x.shape[:-1], -1)

        CycledMLP.__module__, CycledMLP.__qualname__ = __name__, "CycledMLP"
        _CYCLED.append(CycledMLP)
    return _CYCLED[0]


def __getattr__(name: str):
    if name == "CycledMLP":
        return cycled_mlp()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


class PathPrior(torch.nn.Module):
    """``DQNConfig.path_prior``: ``q + beta * o[..., lo:lo + A]``, the action values ``q [*, K, A]``
    plus a fixed multiple of the observation's target path (``task.target_path``: 1 for each move a
    shortest path takes). It has no parameters. With ``path_prior_in="acting"`` it biases the choice
    of action only; with ``"values"`` it is also in the TD target and the loss (a skip connection of
    fixed weight from the planner feature to the values, the network learning the rest).

    ``escape`` > 0 is the loop escape (``swarmq evaluate --loop-escape``; in training,
    ``DQNConfig.loop_escape``): an agent back on a cell it left ``n`` times in its last moves
    (``("agents", "revisits")`` ``[*, K, 1]``, ``task.revisit_window``) has the prior at
    ``beta * (1 + escape * n)``, so a loop among free cells grows it until the path's moves, each
    one step nearer the target, outweigh the values."""

    def __init__(self, beta: float, lo: int, n_actions: int, escape: float = 0.0):
        super().__init__()
        self.beta, self.lo, self.hi, self.escape = beta, lo, lo + n_actions, escape

    def forward(self, q: torch.Tensor, obs: torch.Tensor, revisits: torch.Tensor | None = None):
        weight = self.beta if revisits is None else self.beta * (1 + self.escape * revisits)
        return q + weight * obs[..., self.lo : self.hi]

    @property
    def reads(self) -> list:
        """The TensorDict entries it reads after the values."""
        return [OBS_KEY, REVISITS_KEY] if self.escape else [OBS_KEY]


def path_prior(cfg, n_inputs: int, escape: float = 0.0) -> PathPrior | None:
    """The :class:`PathPrior` of ``cfg`` for observations of ``n_inputs`` features (the target path
    sits before the last move, at the observation's end), with the loop escape ``escape``, or
    None without one."""
    if not cfg.path_prior:
        return None
    A = cfg.task.n_actions
    return PathPrior(cfg.path_prior, n_inputs - A * (1 + int(cfg.task.last_move)), A, escape)


def policy_modules(value: TensorDictModule, action_spec, eps_start: float, eps_end: float,
                   eps_frames: int, masked: bool = False, prior: PathPrior | None = None):  # fmt: skip
    """``(policy, explorer, egreedy)``: the greedy Q-value policy, the same with epsilon-greedy
    exploration, and the exploration module (call ``egreedy.step(frames)`` to anneal it);
    ``masked``: both choose among ``("agents", "action_mask")``'s legal actions only; ``prior``:
    the values are the network's plus the path prior (DQNLoss reads the values of the policy it is
    given, so the run gives it this policy only with ``path_prior_in="values"``)."""
    from torchrl.modules import EGreedyModule, QValueModule

    mask = MASK_KEY if masked else None
    qvalue = QValueModule(
        spec=action_spec,
        action_value_key=VALUE_KEY,
        out_keys=[ACTION_KEY, VALUE_KEY, ("agents", "chosen_action_value")],
        action_mask_key=mask,
    )
    parts = [value, qvalue]
    if prior is not None:
        parts.insert(1, TensorDictModule(prior, in_keys=[VALUE_KEY, *prior.reads],
                                         out_keys=[VALUE_KEY]))  # fmt: skip
    policy = TensorDictSequential(*parts)
    egreedy = EGreedyModule(
        spec=action_spec,
        eps_init=eps_start,
        eps_end=eps_end,
        annealing_num_steps=eps_frames,
        action_key=ACTION_KEY,
        action_mask_key=mask,
    )
    return policy, TensorDictSequential(policy, egreedy), egreedy


def all_networks_on(value: TensorDictModule, obs: torch.Tensor, n_agents: int) -> torch.Tensor:
    """``obs [*, F]`` -> ``[*, K, A]``: every agent's network on every observation."""
    x = obs.unsqueeze(-2).expand(*obs.shape[:-1], n_agents, obs.shape[-1])
    return value.module(x)


def share_max(value: TensorDictModule, opt: torch.optim.Optimizer, obs: torch.Tensor,
              n_agents: int, steps: int) -> dict:  # fmt: skip
    """Deep SIE: regress every network toward the element-wise max over the networks on ``obs [N, F]``
    (see the module docstring). Returns the mean and largest shortfall ``max(Q* - Q_k, 0)`` before
    and after, and the final loss."""
    with torch.no_grad():
        q0 = all_networks_on(value, obs, n_agents)
        target = agent_max(q0, dim=1).expand_as(q0)
    loss = torch.zeros(())
    for _ in range(steps):
        loss = (all_networks_on(value, obs, n_agents) - target).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        gap1 = (target - all_networks_on(value, obs, n_agents)).clamp(min=0)
    gap0 = target - q0
    return {
        "gap_before": float(gap0.mean()),
        "gap_after": float(gap1.mean()),
        "max_gap_after": float(gap1.max()),
        "loss": float(loss.detach()),
    }


def cycle_networks(weights: dict, n_from: int, n_to: int) -> dict:
    """Per-agent value-network weights (each tensor ``[n_from, ...]``) for ``n_to`` agents, agent
    ``k`` taking network ``k mod n_from``. Agents are interchangeable in the formation task (any
    agent may take any target, and no observation names an agent), so a network trained as agent
    ``j`` is a policy for any agent; with ``n_to == n_from`` the weights are unchanged."""
    bad = [k for k, v in weights.items() if v.dim() == 0 or v.shape[0] != n_from]
    if bad:
        raise ValueError(f"checkpoint: {bad[0]} is not a stack of {n_from} agents' networks")
    idx = torch.arange(n_to) % n_from
    return {k: v[idx.to(v.device)] for k, v in weights.items()}


class PooledNetworks(torch.nn.Module):
    """``[*, K, F] -> [*, K, A]``: each agent's values from all ``n`` networks of ``value`` (a
    per-agent :func:`value_network`) on its own observation (:func:`all_networks_on`), pooled over
    the networks by :func:`~swarmq_torch.learn.seam.pool_agents`: ``"mean"`` (an ensemble) or
    ``"max"`` (Eq. 6's element-wise max, here at acting time). Any number ``K`` of agents can act;
    each costs ``n`` networks' forward pass."""

    def __init__(self, value: TensorDictModule, n: int, pool: str):
        super().__init__()
        self.value, self.n, self.pool = value, n, pool

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return pool_agents(all_networks_on(self.value, obs, self.n), -2, self.pool)


def greedy_policy(weights: dict, cfg, n_inputs: int, n_agents: int, epsilon: float = 0.0,
                  escape: float = 0.0, pool: str | None = None):  # fmt: skip
    """The policy of trained value-network ``weights`` for ``n_agents`` agents: greedy, or with
    ``epsilon`` epsilon-greedy, with the path prior's loop escape ``escape`` (:class:`PathPrior`).
    ``n_inputs`` is the observation size of the task it acts in. ``pool`` (``"mean"`` or
    ``"max"``; per-agent ``weights`` only): every agent acts on all the networks' values, pooled
    (:class:`PooledNetworks`); without it agent ``k`` acts with network ``k``."""
    from torchrl.data import Categorical, Composite

    A, n_nets = cfg.task.n_actions, next(iter(weights.values())).shape[0] if pool else n_agents
    value = value_network(n_inputs, n_nets, cfg.spec.shared, cfg.hidden, cfg.depth, cfg.device, A)
    try:
        value.load_state_dict(weights)
    except RuntimeError as e:
        raise ValueError(f"checkpoint: the value network does not load ({e})") from None
    if pool:
        value = TensorDictModule(PooledNetworks(value, n_nets, pool), in_keys=[OBS_KEY],
                                 out_keys=[VALUE_KEY])  # fmt: skip
    K = n_agents
    spec = Composite(agents=Composite(action=Categorical(A, shape=(K,)), shape=(K,)))
    policy, explorer, _ = policy_modules(value, spec.to(cfg.device), epsilon, epsilon, 1,
                                         cfg.action_mask, path_prior(cfg, n_inputs, escape))  # fmt: skip
    return explorer if epsilon > 0 else policy


def mlp_layers(params) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """``[(weight, bias)]`` of a ``MultiAgentMLP``'s linear layers, in order, from its parameters
    (a TensorDict keyed ``"0", "weight"``, ``"2", "weight"``, ...; its ``params``, or the target
    copy a loss keeps), or from a state dict of the value network (a checkpoint's ``value``). The
    tensors themselves, so in-place updates stay visible."""
    items = params.items() if isinstance(params, dict) else params.items(True, True)
    flat = {".".join(k) if isinstance(k, tuple) else k: v for k, v in items}
    idx = sorted({int(k.split(".")[-2]) for k in flat})
    return [(flat[f"{i}.weight"] if f"{i}.weight" in flat else _suffix(flat, f"{i}.weight"),
             flat[f"{i}.bias"] if f"{i}.bias" in flat else _suffix(flat, f"{i}.bias"))
            for i in idx]  # fmt: skip


def _suffix(flat: dict, end: str) -> torch.Tensor:
    (key,) = [k for k in flat if k.endswith("." + end)]
    return flat[key]


def mlp_forward(layers, shared: bool, x: torch.Tensor, sparse: bool = False,
                every: bool = False, hidden: torch.dtype | None = None) -> torch.Tensor:  # fmt: skip
    """``MultiAgentMLP``'s forward (ReLU between layers) as plain tensor operations, bit for bit:
    one ``linear`` per layer when the agents share the network, one batched ``matmul`` over the
    agent dim (``[N, K, F]`` against ``[K, F, O]``) when each agent has its own (what the module's
    ``vmap`` computes). No parameter swapping, so it is cheaper to call (tested equal, gradients
    included).

    ``every``: ``x [N, K, F]`` through every agent's network -> ``[N * K, K, A]`` (network ``m`` on
    agent ``k``'s row at ``[n * K + k, m]``). ``sparse``: the first layer on the nonzero inputs only
    (:mod:`~swarmq_torch.learn.deep.sparse_input`, ``DQNConfig.first_layer``): the same maths,
    another rounding. ``hidden``: the dtype of the layers before the output layer
    (``DQNConfig.precision``; None: the parameters' own; the sparse first layer stays float32):
    their inputs and parameters are cast to it, and the output layer reads their ReLU in
    float32, so the values (and the argmax among close ones) keep float32's resolution; the
    gradients reach the float32 parameters through the casts (float32 master weights).

    Biases and ReLUs are applied in place (the same values as fresh tensors): in ``dqn-sie``'s
    every-network passes each activation is megabytes, and a fresh one per operation cost more in
    allocation and page faults than the operation itself. Per-agent networks keep their
    activations network-major, ``[K, N, U]``, so each batched product reads contiguous rows; the
    result is a ``[N, K, A]`` view of it."""
    w, b = layers[0]
    hidden = hidden if len(layers) > 1 else None  # one layer: it is the output layer
    if sparse:
        h = (sparse_first_layer(x, w, b, True, every) if shared
             else network_major_first_layer(x, w, b, every))  # fmt: skip
    else:
        x, w, b = _cast(hidden, x, w, b)
        h = _layer(every_network(x) if every else x, w, b, shared, first=True)
    for i, (w, b) in enumerate(layers[1:], 2):
        h = torch.relu_(h)
        if i < len(layers):  # the sparse first layer's output is float32: cast it here
            h, w, b = _cast(hidden, h, w, b)
        elif hidden is not None:
            h = h.float()
        h = _layer(h, w, b, shared)
    return h if shared else h.transpose(-3, -2)


def _cast(dtype: torch.dtype | None, *ts: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """``ts`` in ``dtype`` (differentiable casts), or as they are when ``dtype`` is None."""
    return ts if dtype is None else tuple(t.to(dtype) for t in ts)


def _layer(h: torch.Tensor, w: torch.Tensor, b: torch.Tensor, shared: bool,
           first: bool = False) -> torch.Tensor:  # fmt: skip
    """One linear layer: ``linear`` for the shared network; per-agent networks network-major,
    ``h [K, N, F]`` (the ``first`` layer: the input's ``[N, K, F]``) through network ``k``'s ``w [K,
    O, F]``, ``b [K, O]`` -> ``[K, N, O]``."""
    if shared:
        return torch.nn.functional.linear(h, w, b)
    h = h.transpose(-3, -2) if first else h
    return torch.matmul(h, w.transpose(-1, -2)).add_(b[:, None, :])
