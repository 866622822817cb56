"""``hdca_farm.Farm``: a live hdca-farm farm as an evaluator for any optimizer in Python.

The same supervisor and worker processes as ``hdca-farm start``: the policies you ask for are
rolled out on the farm's workers, a worker that crashes is replaced and its jobs re-queued, and
the results are the same whatever the number of workers::

    with hdca_farm.Farm("Hopper", workers=2, policy="linear") as farm:
        seeds = hdca_farm.eval_seeds(0, episodes=4)          # or any uint64 seeds
        ev = farm.evaluate(thetas, seeds=seeds)              # thetas: (n, farm.dim) float64
        ev.returns                                           # (n, 4) true returns

The native half (``hdca_farm_native``, crates/hdca-py) is built into the venv by
``scripts/provision --python-api``. This module checks every input before it reaches the farm,
converts to and from numpy, and makes the farm a context manager.
"""

from __future__ import annotations

import ctypes
import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional, Sequence, Union

import numpy as np

PathLike = Union[str, os.PathLike]
_ROOT = Path(__file__).resolve().parents[2]
_MUJOCO = _ROOT / ".deps" / "mujoco" / "lib" / "libmujoco.so.3.17.0"
_native: Any = None


def _load_native() -> Any:
    """Import hdca_farm_native. A wheel of it carries libmujoco; the editable build of
    ``scripts/provision --python-api`` links the checkout's, which is loaded first when the
    module cannot find it on its own."""
    global _native
    if _native is None:
        try:
            import hdca_farm_native
        except ImportError as first:
            if "libmujoco" not in str(first) or not _MUJOCO.is_file():
                raise ImportError(
                    f"hdca_farm.Farm needs its native module ({first}): build it into this venv with "
                    "`scripts/provision --python-api`"
                ) from None
            ctypes.CDLL(str(_MUJOCO), mode=ctypes.RTLD_GLOBAL)
            import hdca_farm_native
        _native = hdca_farm_native
    return _native


def _binary(binary: Optional[PathLike]) -> str:
    """The hdca-farm executable whose ``worker`` subcommand serves the farm's slots."""
    for candidate in (
        binary,
        os.environ.get("HDCA_FARM_BIN"),
        shutil.which("hdca-farm"),
        _ROOT / "target" / "release" / "hdca-farm",
        _ROOT / "target" / "debug" / "hdca-farm",
    ):
        if candidate and Path(candidate).is_file():
            return str(candidate)
    raise FileNotFoundError(
        "no hdca-farm binary for the workers: pass binary=..., set HDCA_FARM_BIN, put hdca-farm on PATH, "
        "or build this checkout's (cargo build --release -p hdca-cli)"
    )


@dataclass(frozen=True)
class Evaluation:
    """What ``Farm.evaluate`` returns, one row per policy and one column per rollout."""

    #: True returns, float64 (n, rollouts); NaN in the rows of failed evaluations.
    returns: np.ndarray
    #: Environment steps of each rollout, int64 (n, rollouts).
    steps: np.ndarray
    #: Returns less ``shift_per_step`` × steps (what a run's `[objective]` shapes); equal to
    #: ``returns`` when the shift is 0.
    shaped: np.ndarray
    #: True where a policy could not be evaluated (it killed every worker that tried it).
    failed: np.ndarray

    @property
    def env_steps(self) -> int:
        """Environment steps this evaluation spent."""
        return int(self.steps.sum())


class Farm:
    """A farm of ``workers`` processes for ``task`` and a ``policy`` ("linear" or "mlp") policy.

    ``normalize`` says what happens to observation normalisation, explicitly: ``"off"`` (the
    policies see raw observations), ``"frozen"`` (the statistics set by ``set_obs_stats`` or
    taken from a policy file by ``load_policy``, else none, stay as they are), or ``"update"``
    (after each ``evaluate`` the rollouts' statistics are merged in, in policy order, as ARS V2
    and a run do). ``task_kwargs`` are Gymnasium constructor arguments of a native task, as a
    run's ``[task]`` table. ``binary`` is the hdca-farm executable (default: $HDCA_FARM_BIN, PATH,
    then this checkout's build).
    """

    def __init__(
        self,
        task: str,
        workers: int = 2,
        policy: str = "linear",
        *,
        hidden: int = 64,
        bias: bool = False,
        normalize: str = "off",
        task_kwargs: Optional[dict] = None,
        binary: Optional[PathLike] = None,
    ) -> None:
        native = _load_native()
        if not isinstance(task, str) or not task:
            raise ValueError(f"task must be a task name such as 'Hopper', got {task!r}")
        if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
            raise ValueError(f"workers must be a positive int, got {workers!r}")
        kwargs = None if task_kwargs is None else json.dumps(task_kwargs)
        self._farm = native.Farm(task, workers, policy, int(hidden), bool(bias), normalize, kwargs, _binary(binary))

    # -- shape ------------------------------------------------------------------------------
    @property
    def dim(self) -> int:
        """Parameters per policy (the width of ``thetas``)."""
        return self._farm.dim

    @property
    def obs_dim(self) -> int:
        return self._farm.obs_dim

    @property
    def act_dim(self) -> int:
        return self._farm.act_dim

    @property
    def task(self) -> str:
        return self._farm.task

    @property
    def workers(self) -> int:
        """Live worker processes."""
        return self._farm.workers

    @property
    def worker_pids(self) -> list:
        """The live workers' process ids."""
        return self._farm.worker_pids

    @property
    def shm_prefix(self) -> Optional[str]:
        """The prefix of this farm's files in /dev/shm; None once closed (none is left then)."""
        return self._farm.shm_prefix

    @property
    def worker_restarts(self) -> int:
        """Workers replaced after a crash so far."""
        return self._farm.worker_restarts

    @property
    def closed(self) -> bool:
        return self._farm.closed

    # -- evaluation -------------------------------------------------------------------------
    def evaluate(
        self,
        thetas: Any,
        seeds: Any,
        rollouts: Optional[int] = None,
        *,
        shift_per_step: float = 0.0,
    ) -> Evaluation:
        """Roll out each row of ``thetas`` (n × dim) once per seed.

        ``seeds`` is either one sequence of seeds shared by every policy (common random numbers:
        every policy starts from the same initial states) or an (n, rollouts) array of each
        policy's own. ``rollouts``, when given, must match. Seeds are uint64; the seeds of
        ``hdca-farm eval --seed S --episodes E`` are ``hdca_farm.eval_seeds(S, E)``.
        """
        self._check_open()
        x = np.asarray(thetas)
        if x.dtype == object or not (np.issubdtype(x.dtype, np.floating) or np.issubdtype(x.dtype, np.integer)):
            raise TypeError(f"thetas must be a numeric array, got dtype {x.dtype}")
        if x.ndim == 1:
            raise ValueError(f"thetas must be 2-D (n, {self.dim}); for one policy pass thetas[None, :]")
        if x.ndim != 2 or x.shape[1] != self.dim or x.shape[0] == 0:
            raise ValueError(f"thetas must have shape (n, {self.dim}) with n >= 1, got {x.shape}")
        x = np.ascontiguousarray(x, dtype="<f8")
        bad = np.argwhere(~np.isfinite(x))
        if len(bad):
            i, j = bad[0]
            raise ValueError(f"thetas[{i}, {j}] is {x[i, j]}: parameters must be finite")
        n = x.shape[0]
        s = self._seeds(seeds, n)
        if rollouts is not None and rollouts != s.shape[1]:
            raise ValueError(f"rollouts = {rollouts}, but seeds give {s.shape[1]} per policy")
        if not np.isfinite(shift_per_step):
            raise ValueError("shift_per_step must be finite")
        returns, steps, failed = self._farm.evaluate(x.tobytes(), n, s.ravel().tolist())
        r = np.asarray(returns, dtype=np.float64).reshape(n, -1)
        st = np.asarray(steps, dtype=np.int64).reshape(n, -1)
        shaped = r - shift_per_step * st if shift_per_step else r.copy()
        return Evaluation(returns=r, steps=st, shaped=shaped, failed=np.asarray(failed, dtype=bool))

    @staticmethod
    def _seeds(seeds: Any, n: int) -> np.ndarray:
        if isinstance(seeds, (int, np.integer)):
            raise ValueError("seeds must be a sequence of seeds (one per rollout), not one int")
        s = seeds if isinstance(seeds, np.ndarray) else np.array(seeds, dtype=object)
        if s.dtype == object:
            flat = s.ravel().tolist()
            if not all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in flat):
                raise TypeError("seeds must be integers")
            if any(not 0 <= int(v) < 2**64 for v in flat):
                raise ValueError("seeds must lie in [0, 2**64)")
            s = np.array([int(v) for v in flat], dtype=np.uint64).reshape(s.shape)
        elif not np.issubdtype(s.dtype, np.integer):
            raise TypeError(f"seeds must be integers, got dtype {s.dtype}")
        elif np.any(s < 0):
            raise ValueError("seeds must lie in [0, 2**64)")
        if s.ndim == 1:
            s = np.broadcast_to(s, (n, s.shape[0]))
        if s.ndim != 2 or s.shape[0] != n or s.shape[1] == 0:
            raise ValueError(f"seeds must have shape (rollouts,) or ({n}, rollouts) with rollouts >= 1, got {np.shape(seeds)}")
        return np.asarray(s, dtype=np.uint64)

    # -- normalisation ------------------------------------------------------------------------
    @property
    def obs_stats(self) -> Optional[dict]:
        """The normalisation the next evaluation uses: {"mean", "std", "count"}, or None when off."""
        st = self._farm.obs_stats
        if st is None:
            return None
        mean, std, count = st
        return {"mean": np.asarray(mean), "std": np.asarray(std), "count": count}

    def set_obs_stats(self, mean: Sequence[float], std: Sequence[float], count: int) -> None:
        """Normalise with (mean, std), as a policy file's ``obs_norm`` holds them."""
        self._check_open()
        self._farm.set_obs_stats([float(v) for v in mean], [float(v) for v in std], int(count))

    def load_policy(self, path: PathLike) -> np.ndarray:
        """The parameters of a policy file (or a run directory's policy.json) as a (dim,) vector, in
        the farm's layout, taking its observation normalisation too when it has one. The file must
        be of this farm's task and shape."""
        from .api import load_policy

        p = load_policy(path)
        doc = json.loads(p.path.read_text())
        arch = doc["architecture"]
        layers = doc["layers"]
        flat: list = []
        for layer in layers:
            flat.extend(np.asarray(layer["weight"], dtype=np.float64).ravel())
            if layer["bias"] is not None:
                flat.extend(layer["bias"])
        theta = np.asarray(flat, dtype=np.float64)
        if theta.shape != (self.dim,) or p.obs_dim != self.obs_dim:
            raise ValueError(f"{p.path}: a {arch} policy of {theta.size} parameters; this farm's have {self.dim}")
        norm = doc.get("obs_norm")
        if norm is not None:
            if self.obs_stats is None:
                raise ValueError(f"{p.path} normalises its observations; start the farm with normalize='frozen'")
            self.set_obs_stats(norm["mean"], norm["std"], max(int(norm["count"]), 2))
        return theta

    def write_policy(self, theta: Any, path: PathLike) -> Path:
        """Write ``theta`` (dim,) with the current normalisation as a policy file, which
        ``hdca-farm eval`` and ``hdca_farm.load_policy`` read."""
        self._check_open()
        t = np.ascontiguousarray(np.asarray(theta, dtype=np.float64).reshape(-1), dtype="<f8")
        if t.shape != (self.dim,):
            raise ValueError(f"theta must have {self.dim} entries, got {t.size}")
        self._farm.write_policy(t.tobytes(), str(path))
        return Path(path)

    # -- lifetime -----------------------------------------------------------------------------
    def close(self) -> None:
        """Stop the workers and remove the farm's shared memory (idempotent)."""
        self._farm.close()

    def _check_open(self) -> None:
        if self._farm.closed:
            raise RuntimeError("the farm is closed")

    def __enter__(self) -> "Farm":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "closed" if self.closed else f"{self.workers} worker{'' if self.workers == 1 else 's'}"
        return f"Farm(task={self.task!r}, dim={self.dim}, {state})"
