"""How often safe-set expansion changes the policy late in a run.

``python -m benchmarks.expansion_firing GEOMETRY D H INSTANCE_SEED [--algorithm A]
[--episodes K] [--tail N] [--seed S] [--budget C] [--patience P] [--step admitted|sphere]
[--target plausible|estimated|reachable] [--reach episodes|visits] [--trace N]``

One run of an instance of ``safelsvi.studies.linear_benchmark``'s family at the linear
preset's optimism (beta_1_scale 1e-4, nu_scale 0.1) with ``safe_set_expansion=True``.  In
each of the last ``--tail`` episodes, pi_k is computed twice at the same parameters: with
expansion and with line 13's argmax.  Printed: the fraction of those episodes in which the
two tables differ at some (s, h) (``fired``) and at a state the episode visits
(``fired_on_path``: what the episode plays changed), the mean regret per episode over the
tail, and that divided by V*; the episodes that could expand (``expansion_episodes``), and
with ``--patience`` the growths of the set of candidates ever admitted and the episode of the
last one (``last_growth``); with ``--trace``, expansion's target at s1 (h = 1)
every ``--trace`` episodes: its width beta_2 ||x_t||_{(Lambda^gamma)^-1} and its margin
tau - tau0 - <x_t, gamma^k> (the target is decided once its width is below the margin's
absolute value).  A diagnosis of the sixth exploration study (expansion that never stops);
the default learning seed 9000 lies outside every seed set of the library.
"""

from __future__ import annotations

import argparse

import numpy as np

from safelsvi.agents import make_agent, planner
from safelsvi.agents.config import EXPANSION_REACH, EXPANSION_TARGETS
from safelsvi.envs.linear_mdp import LinearMDPEnv
from safelsvi.studies import linear_benchmark as lb


class _Recorder:
    """The environment, with the state of each step of an episode written to ``visited``."""

    def __init__(self, env: LinearMDPEnv, visited: list[int]) -> None:
        self._env, self._visited = env, visited

    def reset(self, **kwargs):
        obs, info = self._env.reset(**kwargs)
        self._visited.append(int(obs))
        return obs, info

    def step(self, action):
        out = self._env.step(action)
        self._visited.append(int(out[0]))
        return out

    def __getattr__(self, name: str):
        return getattr(self._env, name)


def _target_at_start(agent, s1: int) -> tuple[int, float, float]:
    """Expansion's target at (s1, h = 1) under the current parameters (whether or not
    expansion is on): its index, width beta_2 ||x_t|| and margin to the first constraint's
    upper bound (-1, NaN, NaN where no target beats the admitted ones).  The margin is to
    the first constraint's upper bound: LinearMDP-v0 has one, one-sided."""
    stack, p = agent._stacked_candidates(0), agent._params(0)
    if stack.upper.shape[-1] != 1:
        raise ValueError("the trace reads one constraint; this problem has "
                         f"{stack.upper.shape[-1]}")
    # Q^k_1 and A^k_1 of every candidate (expansion on or not)
    q, adm = planner.evaluate(stack.phi, stack.valid, stack.upper, stack.lower, p,
                              agent._bonus_beta, agent.planner.nu_at(stack.upper, stack.lower),
                              agent.H, agent.safe, x=stack.x, one_sided=stack.one_sided)
    reach = agent._reach(stack, 0)
    if reach is not None:  # s1's own count and radius
        remaining = reach.remaining if np.ndim(reach.remaining) == 0 else reach.remaining[s1]
        reach = planner.Reach(remaining, None if reach.radius is None else reach.radius[s1])
    gain, x_t, _ = planner.expansion_targets(q[s1], adm[s1], stack.phi[s1], stack.valid[s1],
                                             stack.upper[s1], stack.lower[s1], p,
                                             agent._estimated_target, reach)
    if not gain:
        return -1, float("nan"), float("nan")
    target = int(np.argmax(np.all(stack.phi[s1] - stack.phi[s1, :1] == x_t, axis=-1)))
    width = float(planner.safety_width(x_t, p))
    return target, width, float(stack.upper[s1][0] - x_t @ p.gamma[:, 0])


def firing(geometry: str, d: int, horizon: int, instance_seed: int, algorithm: str = "ncs-lsvi",
           episodes: int = 5000, tail: int = 500, seed: int = 9000, budget: float | None = None,
           step: str = "sphere", patience: int | None = None, trace: int = 0,
           target: str = "plausible",
           traced: list[tuple[int, int, float, float]] | None = None,
           reach: str = "episodes") -> dict[str, float]:
    """The fraction of the last ``tail`` episodes whose pi_k expansion changed, and the
    tail's regret per episode / V*."""
    inst = lb.Instance(geometry, d, horizon, instance_seed)
    env = LinearMDPEnv(**inst.env_kwargs)
    base = dict(lb._algorithms(geometry))[algorithm]
    extra = {} if budget is None else {"expansion_budget": budget}
    if patience is not None:
        extra["expansion_patience"] = patience
    if target != "plausible":
        extra["expansion_target"] = target
    if reach != "episodes":
        extra["expansion_reach"] = reach
    agent = make_agent(env, algorithm, episodes=episodes, rng=np.random.default_rng(seed),
                       preset="practical", **base, beta_1_scale=1e-4, nu_scale=0.1,
                       safe_set_expansion=True, expansion_step=step, **extra)
    env.reset(seed=seed + 1)
    fired, on_path, regret = [], [], []
    last_growth = -1
    visited: list[int] = []
    recorder = _Recorder(env, visited)
    for k in range(episodes):
        growths = agent.safe_set_growths  # plan_if_due below may count episode k's growth
        if k >= max(agent.k_prime, episodes - tail):
            agent.plan_if_due()
            played = agent._greedy_table()[1].copy()
            was_on = agent._expansion_on
            agent._expansion_on = False  # line 13's argmax at the same parameters
            agent._parameters_changed()
            argmax = agent._table_actions(agent._greedy_index())
            agent._expansion_on = was_on
            agent._parameters_changed()
            fired.append(not np.array_equal(played, argmax))
        if trace and k >= agent.k_prime and k % trace == 0 \
                and traced is not None:
            agent.plan_if_due()
            traced.append((k, *_target_at_start(agent, int(env.start_state))))
        visited.clear()
        regret.append(agent.run_episode(recorder)["regret"])
        if agent.safe_set_growths > growths:
            last_growth = k
        if len(fired) > len(on_path):  # the states this episode visited, step by step
            on_path.append(any(not np.array_equal(played[h, s], argmax[h, s])
                               for h, s in enumerate(visited[:agent.H])))
    out = {"fired": float(np.mean(fired)) if fired else float("nan"),
           "fired_on_path": float(np.mean(on_path)) if on_path else float("nan"),
           "tail_regret": float(np.mean(regret[-tail:])),
           "expansion_episodes": float(agent.expansion_episodes)}
    if patience is not None:
        out["growths"] = float(agent.safe_set_growths)
        out["last_growth"] = float(last_growth)
    v_star = getattr(env, "optimal_value", None)
    if callable(v_star):
        out["tail_regret_over_v_star"] = out["tail_regret"] / float(v_star())
    return out


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.expansion_firing")
    parser.add_argument("geometry", choices=lb.GEOMETRIES)
    parser.add_argument("d", type=int)
    parser.add_argument("horizon", type=int)
    parser.add_argument("instance_seed", type=int)
    parser.add_argument("--algorithm", default="ncs-lsvi", choices=("ncs-lsvi", "slucb-qvi"))
    parser.add_argument("--episodes", type=int, default=5000)
    parser.add_argument("--tail", type=int, default=500)
    parser.add_argument("--seed", type=int, default=9000)
    parser.add_argument("--budget", type=float, default=None)
    parser.add_argument("--patience", type=int, default=None)
    parser.add_argument("--step", default="sphere", choices=("admitted", "sphere"))
    parser.add_argument("--target", default="plausible", choices=EXPANSION_TARGETS)
    parser.add_argument("--reach", default="episodes", choices=EXPANSION_REACH,
                        help="with --target reachable: the probes a state counts on")
    parser.add_argument("--trace", type=int, default=0, metavar="N",
                        help="print expansion's target at s1 every N episodes (sphere)")
    args = parser.parse_args(argv)
    traced: list[tuple[int, int, float, float]] = []
    out = firing(args.geometry, args.d, args.horizon, args.instance_seed, args.algorithm,
                 args.episodes, args.tail, args.seed, args.budget, args.step, args.patience,
                 args.trace, args.target, traced, args.reach)
    for k, target, width, margin in traced:
        print(f"k={k} target={target} width={width:.4g} margin={margin:.4g}")
    print(" ".join(f"{k}={v:.4g}" for k, v in out.items()))


if __name__ == "__main__":
    main()
