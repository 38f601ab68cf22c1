"""How often a trained run's greedy agents take a move their target path marks.

    python3 scripts/path_agreement.py --run runs/DIR --maps maze:validation --n-maps 20 [--show-loop]
        [--agent-networks cycle] [--stuck] [--loop-escape G] [--give-way P]

For a run trained with ``task.target_path=true``: one greedy episode per map (the evaluation's
rules), and over the agent-steps of agents still moving (not on a target, world not over), the
fraction whose move is one the target path marks, overall and over the first 50 steps. With
``path_prior`` large, the network's own choices hardly show; this says how much (docs/dqn.md).
``--show-loop``: the last 4 steps of the first agent still moving on the first unsolved map (cell,
move, target path, values), to see a greedy loop. ``--stuck``: every agent left off a target on an
unsolved map (with blocking, of the maps some policy can solve), by what its last move ran into:
``head_on`` (an unfinished agent whose own last move was onto this agent's cell: a swap, which
blocking forbids, so a greedy pair waits forever), ``finished`` (an agent on its target),
``queued`` (another unfinished agent) or ``free`` (a free cell: still moving, a loop).
``--loop-escape G``: the agents act with ``swarmq evaluate``'s loop escape (its default window);
``--give-way P``: with its give-way rule.
"""

from __future__ import annotations

import argparse
import json

import torch

from swarmq_torch.config import ConfigError
from swarmq_torch.envs.rollout import greedy_episodes
from swarmq_torch.learn.deep.trainer import LoadedPolicy, acting_task, eval_task
from swarmq_torch.runs.evaluation import (
    AGENT_NETWORKS,
    EvalRequest,
    check_give_way,
    check_loop_escape,
    unsolvable_under_blocking,
)
from swarmq_torch.runs.folder import RunFolder
from swarmq_torch.sim.world import ACTION_DELTAS


def agreement(run: str, maps: str, n_maps: int, show_loop: bool = False,
              agent_networks: str = "own", stuck: bool = False,
              loop_escape: float = 0.0, give_way: int = 0) -> dict:  # fmt: skip
    check_loop_escape(loop_escape)
    check_give_way(give_way)
    ck = RunFolder(run).checkpoint()
    cfg = ck.config
    if not cfg.task.target_path:
        raise SystemExit(f"run: {run} was trained without task.target_path")
    loaded = LoadedPolicy.from_payload(cfg, ck.payload, None, run)
    task = acting_task(cfg, eval_task(cfg), EvalRequest(loop_escape=loop_escape, give_way=give_way))
    worlds = cfg.task.map_set(maps, n_maps)
    policy = loaded.policy(worlds[0], 0.0, task, agent_networks, loop_escape)
    count = {"moving": 0, "moved_on_path": 0, "moving_first50": 0, "moved_on_path_first50": 0}
    clock = {"step": 0, "over": None, "offset": 0, "next_offset": 0}
    trace: list = []  # (cell, move, target path, values) of every step, with --show-loop
    last: dict = {}  # map index -> (cells, moves, terminated) at its last step, with --stuck

    def act(td):
        td = policy(td)
        a, bits = td["agents", "action"], td["agents", "target_step"]
        live = ~td["agents", "terminated"][..., 0] & ~clock["over"][:, None]
        hit = bits.gather(-1, a[..., None])[..., 0] > 0
        for tag in ("", "_first50") if clock["step"] < 50 else ("",):
            count["moving" + tag] += int(live.sum())
            count["moved_on_path" + tag] += int((hit & live).sum())
        clock["step"] += 1
        if show_loop:
            keys = ("cell", "action", "target_step", "action_value")
            trace.append([td["agents", k].clone() for k in keys])
        if stuck:
            cell, term = td["agents", "cell"], td["agents", "terminated"][..., 0]
            for b in (~clock["over"]).nonzero()[:, 0].tolist():
                last[clock["offset"] + b] = (cell[b].clone(), a[b].clone(), term[b].clone())
        return td

    def watch(env):
        clock["over"] = env.over.clone()
        if not bool(env.over.any()) and env.steps.max() == 0:
            clock["step"] = 0
            clock["offset"] = clock["next_offset"]
            clock["next_offset"] += env.batch_size[0]

    rows = greedy_episodes(act, worlds, task, on_step=watch)
    H = worlds[0].height
    failed = [i for i, r in enumerate(rows) if r["success_rate"] < 1]
    loop = _loop(trace, worlds, failed[0]) if show_loop and failed else None
    return {
        "run": run, "maps": maps, "n_maps": len(worlds),
        "success": sum(r["success_rate"] for r in rows) / len(rows),
        "on_path": count["moved_on_path"] / max(count["moving"], 1),
        "on_path_first50": count["moved_on_path_first50"] / max(count["moving_first50"], 1),
        **count,
        **({"loop": loop} if loop else {}),
        **({"stuck": _stuck(last, H, _solvable(failed, worlds, task))} if stuck else {}),
    }  # fmt: skip


def _solvable(failed: list[int], worlds: list, task) -> list[int]:
    """``failed`` without the maps no policy solves under the task's blocking rule."""
    if not task.agent_blocking:
        return failed
    sealed = set(unsolvable_under_blocking([worlds[i] for i in failed]))
    return [b for j, b in enumerate(failed) if j not in sealed]


def _stuck(last: dict, H: int, failed: list[int]) -> dict:
    """The agents off a target at the end of each map of ``failed``, by what their last move ran into
    (see the module docstring), with each one's map, cell, move and the cell it moved toward."""
    counts, agents = {"head_on": 0, "finished": 0, "queued": 0, "free": 0}, []
    for b in failed:
        cells, moves, term = (t.tolist() for t in last[b])
        dest = [(c // H + ACTION_DELTAS[m][0]) * H + c % H + ACTION_DELTAS[m][1]
                for c, m in zip(cells, moves)]  # fmt: skip
        holder = {c: k for k, c in enumerate(cells)}
        for k in (i for i, t in enumerate(term) if not t):
            j = holder.get(dest[k])
            kind = ("free" if j is None else "finished" if term[j]
                    else "head_on" if dest[j] == cells[k] else "queued")  # fmt: skip
            counts[kind] += 1
            c = cells[k]
            agents.append(
                {"map": b, "agent": k, "cell": [c // H, c % H], "move": moves[k], "into": kind}
            )
    return {**counts, "agents": agents}


def _loop(trace: list, worlds: list, b: int) -> dict:
    """The last 4 steps of map ``b``'s first agent not on a target at the end."""
    H = worlds[b].height
    cells = trace[-1][0][b]
    k = next(k for k in range(cells.shape[0]) if trace[-1][2][b, k].sum() > 0)
    steps = []
    for cell, move, bits, q in trace[-4:]:
        c = int(cell[b, k])
        steps.append({"cell": [c // H, c % H], "move": int(move[b, k]),
                      "target_path": bits[b, k].tolist(),
                      "values": [round(float(v), 3) if v > -1e30 else None for v in q[b, k]]})  # fmt: skip
    return {"map": b, "agent": k, "last_steps": steps}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", required=True)
    p.add_argument("--maps", default="heldout")
    p.add_argument("--n-maps", type=int, default=20)
    p.add_argument("--show-loop", action="store_true")
    p.add_argument("--stuck", action="store_true", help="list the agents left off a target")
    p.add_argument(
        "--agent-networks",
        choices=AGENT_NETWORKS,
        default="own",
        help="a run with one network per agent on maps of another K (swarmq evaluate's)",
    )
    p.add_argument("--loop-escape", type=float, default=0.0, help="swarmq evaluate's")
    p.add_argument("--give-way", type=int, default=0, help="swarmq evaluate's")
    a = p.parse_args()
    torch.set_num_threads(1)
    try:
        rep = agreement(a.run, a.maps, a.n_maps, a.show_loop, a.agent_networks, a.stuck,
                        a.loop_escape, a.give_way)  # fmt: skip
    except ConfigError as e:  # a bad option: one line naming it, as swarmq's commands do
        p.error(str(e))
    print(json.dumps(rep))


if __name__ == "__main__":
    main()
