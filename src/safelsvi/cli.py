"""Command-line interface: ``safelsvi <command>``.

Commands:
    demo   roll out the safe policy on Merge-v0 and print the optimal safe value V*(s1)
    envs   list the registered environments
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

import numpy as np


def _demo(args: argparse.Namespace) -> int:
    import safelsvi

    env = safelsvi.make(args.env)
    obs, _ = env.reset(seed=args.seed)
    print(f"{args.env}: H={env.horizon}, d={env.feature_dim}, L={env.feature_bound:.3f}, "
          f"{len(env.candidate_actions(obs, 0))} candidate actions at s1")
    total, safe = 0.0, True
    for h in range(env.horizon):
        action = env.safe_action(obs, h)
        obs, reward, _, _, info = env.step(action)
        total += info["true_reward"]
        safe &= not info["violation"]
        print(f"  h={h}  a0={np.array2string(action, precision=4)}  y={obs[1]:+.4f}  "
              f"lane margin={info['margin']:.4f}  reward={reward:+.4f} "
              f"(true {info['true_reward']:.4f})")
    v_star = env.optimal_value()
    print(f"safe policy: return {total:.4f}, {'no violation' if safe else 'VIOLATION'}")
    print(f"optimal safe value V*(s1) = {v_star:.4f}  (regret of the safe policy per episode "
          f"{v_star - total:.4f})")
    return 0


def _envs(args: argparse.Namespace) -> int:
    from safelsvi.envs import ENVIRONMENTS

    for short, (_, _, description) in ENVIRONMENTS.items():
        print(f"{short:<22} {description}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="safelsvi", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    demo = sub.add_parser("demo", help="roll out the safe policy and print V*(s1)")
    demo.add_argument("--env", default="Merge-v0")
    demo.add_argument("--seed", type=int, default=0)
    demo.set_defaults(func=_demo)
    envs = sub.add_parser("envs", help="list the registered environments")
    envs.set_defaults(func=_envs)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args))
    except ValueError as exc:
        print(f"safelsvi: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
