"""Item 2b: rlberry-scool's LSVIUCBAgent on the same linear MDP, through its own code.

rlberry-scool pins gymnasium < 0.30, so it lives in its own virtual environment
(``benchmarks/.venv-rlberry`` by default, created with ``python -m venv`` and ``pip install
rlberry-scool``; or ``--rlberry-venv PATH``).  The peer is never a dependency of safelsvi.

The driver side (:func:`ensure_venv`, :func:`export_mdp`, :func:`run_peer`) runs in the
benchmark's own interpreter: it writes the LinearMDP-v0 instance as plain arrays (the
feature of every (state, action) pair, the transition probabilities and mean rewards of
step 0) and runs this file as a script with the venv's interpreter.  The peer side
(:func:`peer_main`) imports only NumPy, Gymnasium and rlberry-scool: it builds a finite
Gymnasium environment with ``Discrete(S)`` states and ``Discrete(n + 1)`` actions (action 0
is a0, actions 1..n the candidates, as in safelsvi's candidate sets), a ``FeatureMap``
that returns the same features, and an ``LSVIUCBAgent`` with ``horizon=H, gamma=1``.

What is timed on the peer side is ``agent._run_lsvi(bonus)``: the planning step that
``LSVIUCBAgent.fit`` runs after every episode (``run_lsvi``: for each h, for each stored
step, for each action, a quadratic form and a dot product in NumPy from Python).  Its data
is filled through the agent's own ``run_episode`` (with ``bonus_scale_factor = 0`` while
filling, i.e. its own random exploration, which is cheaper than its optimistic policy and
stores exactly the same arrays).  rlberry-scool pools the steps of all h (its transitions
are time-homogeneous), so one planning call evaluates
pairs = H * (k * H stored steps) * (n + 1) actions.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

PEER_PACKAGE = "rlberry-scool"
DEFAULT_VENV = Path(__file__).resolve().parent / ".venv-rlberry"


# ============================================================================ driver side
def _venv_python(venv: Path) -> Path:
    return venv / ("Scripts/python.exe" if os.name == "nt" else "bin/python")


def _tail(text: str, lines: int = 15) -> str:
    return "\n".join(text.strip().splitlines()[-lines:])


def _peer_works(python: Path) -> tuple[bool, str]:
    probe = ("import importlib.metadata as m, rlberry_scool.agents.linear.lsvi_ucb; "
             "print(m.version('rlberry-scool'))")
    try:
        proc = subprocess.run([str(python), "-c", probe], capture_output=True, text=True,
                              timeout=300)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return False, f"{type(exc).__name__}: {exc}"
    if proc.returncode != 0:
        return False, _tail(proc.stderr)
    return True, proc.stdout.strip()


def ensure_venv(venv: str | Path | None, create: bool = True) -> dict[str, Any]:
    """The peer interpreter: ``{"ok", "python", "version"}`` or ``{"ok": False, "error"}``.

    With ``venv`` None the default venv is used.  A venv that does not exist yet is
    created (``python -m venv`` then ``pip install rlberry-scool``) when ``create`` is true;
    an existing default venv that does not import rlberry-scool is installed into again,
    an existing explicit one is reported as it is.
    """
    explicit = venv is not None
    path = Path(venv) if explicit else DEFAULT_VENV
    python = _venv_python(path)
    log: list[str] = []
    if python.exists():
        ok, info = _peer_works(python)
        if ok:
            return {"ok": True, "python": str(python), "venv": str(path), "version": info,
                    "created": False}
        log.append(f"existing venv does not import rlberry_scool: {info}")
        if explicit:
            return {"ok": False, "venv": str(path), "error": "\n".join(log)}
    if not create:
        return {"ok": False, "venv": str(path), "error": "not created (skipped)"}
    steps = [[sys.executable, "-m", "venv", str(path)],
             [str(python), "-m", "pip", "install", "--disable-pip-version-check", "-q",
              PEER_PACKAGE]]
    started = time.perf_counter()
    for cmd in steps:
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True, timeout=1800)
        except (OSError, subprocess.TimeoutExpired) as exc:
            return {"ok": False, "venv": str(path),
                    "error": f"{' '.join(cmd[1:4])}: {type(exc).__name__}: {exc}"}
        if proc.returncode != 0:
            return {"ok": False, "venv": str(path),
                    "error": f"`{' '.join(cmd[-3:])}` exited {proc.returncode}:\n"
                             f"{_tail(proc.stdout + proc.stderr)}"}
    ok, info = _peer_works(python)
    if not ok:
        return {"ok": False, "venv": str(path), "error": info}
    return {"ok": True, "python": str(python), "venv": str(path), "version": info,
            "created": True, "install_seconds": time.perf_counter() - started}


def export_mdp(env_kwargs: dict[str, Any], path: str | Path) -> dict[str, Any]:
    """Write LinearMDP-v0(**env_kwargs) as arrays for the peer; returns its sizes."""
    import numpy as np

    from safelsvi.envs import make

    p = make("LinearMDP-v0", **env_kwargs).unwrapped
    S, d = p.n_states, p.feature_dim
    feats, probs, rewards = [], [], []
    for s in range(S):
        actions = np.vstack([p.safe_action(s, 0)[None, :], p.candidate_actions(s, 0)])
        phi = p.features(s, actions, 0)  # (n + 1, d), a0 first: safelsvi's candidate set
        pr = np.clip(p.transition_probabilities(s, actions, 0), 0.0, None)
        feats.append(phi)
        probs.append(pr / pr.sum(axis=1, keepdims=True))
        rewards.append(p.true_rewards(s, actions, 0))
    np.savez(path, features=np.stack(feats), probs=np.stack(probs),
             rewards=np.stack(rewards), horizon=p.horizon, start_state=p.start_state)
    return {"n_states": S, "d": d, "n_actions_with_a0": int(feats[0].shape[0]),
            "horizon": int(p.horizon)}


def run_peer(python: str, npz: str | Path, ks: list[int], reps: int, timeout: float = 3600
             ) -> dict[str, Any]:
    """Run :func:`peer_main` in the peer venv; its JSON result, or ``{"error": ...}``."""
    out = Path(str(npz) + ".json")
    cmd = [python, str(Path(__file__).resolve()), "--npz", str(npz), "--out", str(out),
           "--ks", ",".join(map(str, ks)), "--reps", str(reps)]
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH",)}
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env,
                              cwd=str(Path(npz).parent))
    except subprocess.TimeoutExpired:
        return {"error": f"peer timed out after {timeout} s"}
    if proc.returncode != 0 or not out.exists():
        return {"error": f"peer exited {proc.returncode}:\n{_tail(proc.stderr)}"}
    return json.loads(out.read_text())


# ============================================================================== peer side
def peer_main(argv: list[str] | None = None) -> None:  # runs in the rlberry-scool venv
    import argparse
    import gc
    import importlib.metadata
    import logging
    import warnings

    import gymnasium as gym
    import numpy as np
    from rlberry_scool.agents.features import FeatureMap
    from rlberry_scool.agents.linear.lsvi_ucb import LSVIUCBAgent

    warnings.simplefilter("ignore")
    logging.disable(logging.WARNING)
    parser = argparse.ArgumentParser()
    parser.add_argument("--npz", required=True)
    parser.add_argument("--out", required=True)
    parser.add_argument("--ks", required=True)
    parser.add_argument("--reps", type=int, default=3)
    args = parser.parse_args(argv)
    data = np.load(args.npz)
    F, P, R = data["features"], data["probs"], data["rewards"]
    H, s0 = int(data["horizon"]), int(data["start_state"])
    S, A, d = F.shape

    class FiniteLinearEnv(gym.Env):
        """S states, A actions (0 = a0), P(s'|s,a) = <phi(s,a), mu(s')>, r = <phi, theta>."""

        def __init__(self):
            self.observation_space = gym.spaces.Discrete(S)
            self.action_space = gym.spaces.Discrete(A)
            self.reward_range = (0.0, 1.0)
            self._rng = np.random.default_rng(0)
            self.s = s0

        def reseed(self, seeder):  # rlberry's seeding protocol
            self._rng = np.random.default_rng(int(seeder.rng.integers(2**32)))
            self.action_space.seed(int(seeder.rng.integers(2**32)))

        def reset(self, *, seed=None, options=None):
            super().reset(seed=seed)
            self.s = s0
            return self.s, {}

        def step(self, action):
            a = int(action)
            reward = float(R[self.s, a])
            self.s = int(self._rng.choice(S, p=P[self.s, a]))
            return self.s, reward, False, False, {}

    class TableFeatureMap(FeatureMap):
        def __init__(self):
            self.shape = (d,)

        def map(self, observation, action):
            return F[int(observation), int(action)]

    def make_agent():
        return LSVIUCBAgent(FiniteLinearEnv(), horizon=H, feature_map_fn=lambda env:
                            TableFeatureMap(), gamma=1.0, bonus_scale_factor=1.0,
                            reg_factor=1.0, seeder=0)

    # its own API end to end (a few episodes of fit), to show the setup is a working one
    start = time.perf_counter()
    api_agent = make_agent()
    api_agent.fit(budget=3)
    api_agent.policy(s0)
    fit_seconds = time.perf_counter() - start

    results = []
    for k in [int(v) for v in args.ks.split(",")]:
        agent = make_agent()
        agent.n_episodes = k
        agent.reset()
        agent.bonus_scale_factor = 0.0  # its own random exploration while filling
        for _ in range(k):
            agent.run_episode()
        agent.bonus_scale_factor = 1.0
        T = int(agent.total_time_steps)
        pairs = H * T * A
        times = []
        for _ in range(args.reps):
            gc.collect()
            t0 = time.perf_counter()
            agent._run_lsvi(agent.bonus_scale_factor)
            times.append(time.perf_counter() - t0)
        med = float(np.median(times))
        results.append({"k": k, "stored_steps": T, "pairs": pairs, "reps": args.reps,
                        "seconds": med, "ns_per_pair": med / pairs * 1e9,
                        "ns_per_pair_all": [t / pairs * 1e9 for t in times]})
    out = {"rlberry_scool_version": importlib.metadata.version("rlberry-scool"),
           "gymnasium_version": gym.__version__, "numpy_version": np.__version__,
           "python": sys.version.split()[0], "n_states": S, "n_actions_with_a0": A, "d": d,
           "horizon": H, "api_fit_3_episodes_seconds": fit_seconds, "results": results,
           "timed": "LSVIUCBAgent._run_lsvi (rlberry_scool.agents.linear.lsvi_ucb.run_lsvi)"}
    Path(args.out).write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    peer_main()
