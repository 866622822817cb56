"""The public Python API: trained policies in your own loop, and a run's metrics as dicts.

    import hdca_farm

    policy = hdca_farm.load_policy("runs/swimmer")        # a run directory or a policy file
    env = policy.make_env()                                # gym.make("Swimmer-v5", **policy.task_kwargs)
    for seed in hdca_farm.eval_seeds(0, episodes=10):      # the episodes of `hdca-farm eval --seed 0`
        obs = policy.reset(env, seed)                      # where hdca-farm starts that episode
        done = False
        while not done:
            obs, reward, terminated, truncated, _ = env.step(policy(obs))
            done = terminated or truncated

    rows = hdca_farm.read_metrics("runs/swimmer")          # [{"iteration": 0, "mean": ...}, ...]

A native task (any in native_tasks.json: Hopper, Ant, ...) starts its episodes with hdca-farm's own
reset noise, drawn from the seed by the project's counter-based generator rather than numpy's, so
``policy.reset`` is needed to get ``hdca-farm eval``'s returns; ``env.reset(seed=...)`` gives
Gymnasium's own initial states, which are as valid but different. On native tasks the actions are
computed bit for bit as in Rust. The facts used here (Gymnasium ids, reset noise, the evaluation
seed path) come from native_tasks.json, which Rust writes (crates/hdca-farm, a test keeps it
current).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path
from typing import Any, Callable, Optional, Union

import numpy as np

from .draws import derive
from .envs import task_kwargs
from .policy import Policy
from .rollout import native_reset

_NATIVE = json.loads((Path(__file__).with_name("native_tasks.json")).read_text())

PathLike = Union[str, "os.PathLike[str]"]


class LoadedPolicy:
    """A trained policy: call it on an observation to get the action (clipped to the task's
    bounds). ``obs_dim``, ``act_dim``, ``task`` (hdca-farm's name: ``Hopper`` or
    ``gym:LunarLanderContinuous-v3``) and ``gym_id`` (what ``gymnasium.make`` takes)."""

    def __init__(self, doc: dict, path: Path) -> None:
        self.path = path
        self.task: str = str(doc.get("task", ""))
        native = _NATIVE["tasks"].get(self.task)
        # Native tasks: Rust's operation order, so actions (and returns) are Rust's bit for bit.
        self._policy, self._params, self._norm = Policy.from_file(doc, exact=native is not None)
        self._views = self._policy.views(self._params)
        self.obs_dim: int = self._policy.obs_dim
        self.act_dim: int = self._policy.act_dim
        if native is not None:
            self.gym_id: str = native["gym_id"]
        elif self.task.startswith("gym:"):
            self.gym_id = self.task[len("gym:") :]
        else:
            raise ValueError(f"{path}: unknown task {self.task!r} (expected a native task or gym:<id>)")
        self._reset: Optional[Callable[[Any, int], np.ndarray]] = native_reset(native["reset"]) if native else None
        # A policy trained with changed [task] arguments records them, and the reset rule they give.
        options = doc.get("task_options") or {}
        #: ``gymnasium.make`` keywords of the task the policy was trained on (its changed
        #: ``[task]`` arguments: ``xml_file``, ``ctrl_cost_weight``, ...); empty for the defaults.
        self.task_kwargs: dict = task_kwargs(options.get("kwargs"))
        if options.get("reset") is not None and native is not None:
            self._reset = native_reset(options["reset"])

    def make_env(self, **kwargs: Any) -> Any:
        """``gymnasium.make`` of the task the policy was trained on: its id with the recorded
        ``task_kwargs`` (so a policy of your own model gets that model), plus ``kwargs`` (e.g.
        ``render_mode``)."""
        import gymnasium as gym

        return gym.make(self.gym_id, **{**self.task_kwargs, **kwargs})

    def use_reset(self, rule: dict) -> None:
        """Start episodes by ``rule`` (the run description's ``reset``, as Rust writes it for a
        task with changed arguments, e.g. another ``reset_noise_scale``) instead of the task's
        default rule. Raises ValueError on a policy of a task without a Rust twin."""
        if self._reset is None:
            raise ValueError(f"{self.task} has no native reset rule to replace")
        self._reset = native_reset(rule)

    def __call__(self, obs: Any) -> np.ndarray:
        obs = np.asarray(obs, dtype=np.float64)
        if obs.shape != (self.obs_dim,):
            raise ValueError(f"observation of shape {obs.shape}; this policy takes ({self.obs_dim},)")
        return self._policy.act(self._views, self._norm, obs)

    def reset(self, env: Any, seed: int) -> np.ndarray:
        """Reset ``env`` to the initial state hdca-farm uses for ``seed`` and return the
        observation: its own reset noise on native tasks, ``env.reset(seed=seed)`` otherwise."""
        if self._reset is not None:
            return np.asarray(self._reset(env, seed), dtype=np.float64)
        return np.asarray(env.reset(seed=seed)[0], dtype=np.float64)

    def __repr__(self) -> str:
        return f"LoadedPolicy(task={self.task!r}, obs_dim={self.obs_dim}, act_dim={self.act_dim}, path={str(self.path)!r})"


def load_policy(path: PathLike) -> LoadedPolicy:
    """A policy from a policy file, or from a run directory (its current ``policy.json``)."""
    p = Path(path)
    if p.is_dir():
        p = p / "policy.json"
    try:
        doc = json.loads(p.read_text())
    except OSError as e:
        raise ValueError(f"cannot read the policy file {p}: {e.strerror}") from None
    except json.JSONDecodeError as e:
        raise ValueError(f"{p}: not JSON ({e})") from None
    if not isinstance(doc, dict) or doc.get("format") != "hdca-farm-policy":
        raise ValueError(f"{p}: not an hdca-farm policy file (its format must be \"hdca-farm-policy\")")
    try:
        return LoadedPolicy(doc, p)
    except (KeyError, TypeError) as e:
        raise ValueError(f"{p}: a malformed policy file ({type(e).__name__}: {e})") from None


def _binary(binary: Optional[PathLike]) -> str:
    """The hdca-farm binary: ``binary``, else $HDCA_FARM_BIN, else ``hdca-farm`` on PATH, else
    this checkout's release build (what ``scripts/hdca-farm`` builds)."""
    repo_build = Path(__file__).resolve().parents[2] / "target" / "release" / "hdca-farm"
    for candidate in (binary, os.environ.get("HDCA_FARM_BIN"), shutil.which("hdca-farm"), repo_build):
        if candidate and Path(candidate).is_file():
            return str(candidate)
    raise FileNotFoundError(
        "no hdca-farm binary: pass binary=..., set HDCA_FARM_BIN, put hdca-farm on PATH, "
        f"or build this checkout's ({repo_build}: cargo build --release -p hdca-cli)"
    )


def export_onnx(source: PathLike, out: PathLike, *, best: bool = False, binary: Optional[PathLike] = None) -> Path:
    """Write the policy of ``source`` (a run directory, or a policy file) as an ONNX model at
    ``out``, through ``hdca-farm export SOURCE --onnx OUT``: input ``obs`` [batch, obs_dim], output
    ``action`` [batch, act_dim], both float64, with the observation normalisation, the layers,
    the tanh and the clipping to the action bounds in the graph. ``best`` exports a run's
    best.json. Returns ``out``; a refusal raises ValueError with hdca-farm's message."""
    cmd = [_binary(binary), "export", str(source), "--onnx", str(out)] + (["--best"] if best else [])
    done = subprocess.run(cmd, capture_output=True, text=True)
    if done.returncode != 0:
        raise ValueError(done.stderr.strip() or f"hdca-farm export exited with {done.returncode}")
    return Path(out)


def eval_seeds(seed: int, episodes: int) -> list[int]:
    """The episode seeds of ``hdca-farm eval --seed SEED --episodes EPISODES``."""
    if episodes < 0:
        raise ValueError("episodes must be >= 0")
    return [derive(int(seed), [int(_NATIVE["eval_kind"]), e]) for e in range(episodes)]


def read_metrics(run_dir: PathLike) -> list[dict]:
    """A run's metrics.jsonl as a list of dicts, one per iteration (``pandas.DataFrame(rows)``
    makes a table of it). A last line cut short by a crash is skipped; any other bad line is an
    error naming it."""
    path = Path(run_dir) / "metrics.jsonl"
    try:
        text = path.read_text()
    except OSError as e:
        raise ValueError(f"cannot read {path}: {e.strerror}") from None
    lines = text.splitlines()
    rows = []
    for i, line in enumerate(lines, 1):
        try:
            row = json.loads(line)
        except json.JSONDecodeError as e:
            if i == len(lines) and not text.endswith("\n"):
                break
            raise ValueError(f"{path}:{i}: not a metrics line ({e})") from None
        if not isinstance(row, dict):
            raise ValueError(f"{path}:{i}: not a metrics line (a JSON object)")
        rows.append(row)
    return rows
