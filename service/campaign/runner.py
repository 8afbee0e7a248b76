"""Running full-order models: run specifications, a process pool, an on-disk cache.

A :class:`RunSpec` says what to run (a step response, a steady deformed state,
a sinusoidal test case) independently of the model; the model's settings and
the spec together form the cache key, so changing a kriging setting or
rebuilding never re-runs the full-order model, and an interrupted campaign
resumes where it stopped. Results are stored as ``.npy`` (no pickle).
"""

from __future__ import annotations

import hashlib
import json
import os
from concurrent.futures import Executor, ProcessPoolExecutor, as_completed
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Mapping, Sequence

import numpy as np

from ..fom import create_model
from ..fom.interface import FullOrderModel
from ..progress import Progress

__all__ = ["RunSpec", "RunError", "run_all", "dask_executor", "execute", "default_cache_dir", "sinusoid_inputs", "ramp_hold_inputs"]

RUNNER_VERSION = 1


class RunError(RuntimeError):
    """A full-order run failed or did not settle."""


@dataclass(frozen=True)
class RunSpec:
    """One full-order run.

    ``kind``:
    * ``"step"``: ``q[:, mode] = sign`` for ``n_steps`` rows at constant ``conditions``; returns ``(n_steps, p)``;
    * ``"steady"``: the settled outputs at ``conditions`` with ``q`` held; returns ``(p,)``.
      ``method="steady"`` asks the model's steady solve (falls back to ramp-and-hold
      when the model has none); ``"ramp"`` always ramps smoothly to ``q`` over
      ``ramp_steps`` and holds (seed fig. 2.8);
    * ``"sinusoid"``: ``q_i = offset_i + a_i sin(omega_i t + phase_i)``, ``t = (n + 1) dt``, for ``n_steps``
      rows (no offsets or phases: the plain sinusoid of table 3.3); returns ``(n_steps, p)``.
    """

    kind: str
    conditions: tuple[tuple[str, float], ...] = ()
    mode: int = 0
    sign: float = 1.0
    q: tuple[float, ...] = ()
    amplitudes: tuple[float, ...] = ()
    omegas: tuple[float, ...] = ()
    offsets: tuple[float, ...] = ()
    phases: tuple[float, ...] = ()
    n_steps: int = 0
    method: str = "steady"
    ramp_steps: int = 200
    settle_tol: float = 1e-9

    def key(self, model: Mapping[str, Any]) -> str:
        spec = {k: v for k, v in self.__dict__.items() if not (k in ("offsets", "phases") and not v)}
        blob = json.dumps({"runner": RUNNER_VERSION, "model": model, "spec": spec}, sort_keys=True, default=str)
        return hashlib.sha256(blob.encode()).hexdigest()


def default_cache_dir() -> Path:
    env = os.environ.get("AEROROM_CACHE")
    if env:
        return Path(env)
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "aerorom" / "runs"


def sinusoid_inputs(amplitudes: Sequence[float], omegas: Sequence[float], n_steps: int, dt: float,
                    offsets: Sequence[float] = (), phases: Sequence[float] = ()) -> np.ndarray:
    """``q_i = offset_i + a_i sin(omega_i t + phase_i)`` at ``t = (n + 1) dt``, shape ``(n_steps, m)``."""
    t = (np.arange(n_steps) + 1.0) * dt
    if not any(offsets) and not any(phases):
        return np.asarray(amplitudes)[None, :] * np.sin(np.outer(t, np.asarray(omegas)))
    m = len(amplitudes)
    off = np.asarray(offsets or [0.0] * m)
    ph = np.asarray(phases or [0.0] * m)
    return off[None, :] + np.asarray(amplitudes)[None, :] * np.sin(np.outer(t, omegas) + ph[None, :])


def ramp_hold_inputs(q: np.ndarray, ramp_steps: int, hold_steps: int) -> np.ndarray:
    """A smooth (1 - cos) ramp from rest to ``q`` over ``ramp_steps`` rows, then ``q`` held."""
    n = np.arange(ramp_steps + hold_steps)
    frac = np.where(n < ramp_steps, 0.5 * (1.0 - np.cos(np.pi * (n + 1) / ramp_steps)), 1.0)
    return frac[:, None] * np.asarray(q, dtype=np.float64)[None, :]


def execute(model: FullOrderModel, spec: RunSpec) -> np.ndarray:
    """Run ``spec`` on ``model`` (in this process)."""
    info = model.info
    cond = dict(spec.conditions)
    if spec.kind == "step":
        return model.step_response(cond, spec.mode, spec.sign, spec.n_steps)
    if spec.kind == "sinusoid":
        q = sinusoid_inputs(spec.amplitudes, spec.omegas, spec.n_steps, info.dt, spec.offsets, spec.phases)
        return model.simulate({k: np.full(spec.n_steps, v) for k, v in cond.items()}, q)
    if spec.kind == "steady":
        qv = np.asarray(spec.q, dtype=np.float64)
        if spec.method == "steady":
            y = model.steady(cond, qv)
            if y is not None:
                return np.asarray(y, dtype=np.float64)
        hold = max(model.settle_steps(cond), 10)
        q = ramp_hold_inputs(qv, spec.ramp_steps, hold)
        hist = model.simulate({k: np.full(len(q), v) for k, v in cond.items()}, q)
        tail = hist[-max(hold // 10, 2) :]
        scale = np.maximum(np.abs(hist).max(axis=0), 1e-300)
        drift = np.abs(tail - tail[-1]).max(axis=0) / scale
        if np.any(drift > max(spec.settle_tol, 1e-12) * 1e3):
            raise RunError(
                f"ramp-and-hold run at {cond}, q={qv.tolist()} did not settle (relative drift {drift.max():.2e} "
                f"over the last {len(tail)} steps); raise the model's settle steps"
            )
        return hist[-1].copy()
    raise ValueError(f"unknown run kind {spec.kind!r}")


@contextmanager
def dask_executor(address: str) -> Iterator[Executor]:
    """A ``concurrent.futures`` executor on the Dask cluster whose scheduler is at ``address``.

    Needs the ``cluster`` extra (``pip install 'aerorom[cluster]'``). Only the
    model settings and run specifications travel; results come back as arrays.
    """
    try:
        from distributed import Client
    except ImportError as exc:
        raise RunError(f"executor {address!r} needs Dask's distributed package: pip install 'aerorom[cluster]'") from exc
    if "://" not in address:
        raise RunError(f"executor must be a Dask scheduler address such as tcp://127.0.0.1:8786, got {address!r}")
    try:
        client = Client(address, timeout=5, set_as_default=False)
    except (OSError, TimeoutError) as exc:
        raise RunError(f"cannot reach the Dask scheduler at {address}: {exc}") from exc
    try:
        yield client.get_executor(pure=False)
    finally:
        client.close()


def _worker(args: tuple[dict[str, Any], list[RunSpec]]) -> list[np.ndarray]:
    settings, specs = args
    model = create_model(settings)
    return [execute(model, s) for s in specs]


def run_all(
    settings: Mapping[str, Any],
    specs: Sequence[RunSpec],
    *,
    workers: int = 1,
    cache_dir: str | Path | None = None,
    label: str = "full-order runs",
    progress: bool | None = None,
    executor: str = "",
) -> list[np.ndarray]:
    """Results of ``specs`` on the model ``settings``, from the cache where present, else run (in parallel).

    ``executor``: ``""`` runs them in a local process pool of ``workers``; a Dask
    scheduler address (``tcp://127.0.0.1:8786``) sends them to that cluster
    (:func:`dask_executor`), ``workers`` then being the batches in flight per worker.
    Results are cached as they arrive, so an interrupted campaign resumes.
    """
    model = create_model(settings)
    model_key = model.provenance()
    cache = Path(cache_dir) if cache_dir is not None else None
    results: list[np.ndarray | None] = [None] * len(specs)
    todo: list[int] = []
    for k, spec in enumerate(specs):
        if cache is not None:
            path = cache / f"{spec.key(model_key)}.npy"
            if path.exists():
                try:
                    results[k] = np.load(path, allow_pickle=False)
                    continue
                except (ValueError, OSError):
                    path.unlink(missing_ok=True)  # a torn write from an interrupted run: redo it
        todo.append(k)

    def store(k: int, value: np.ndarray) -> None:
        results[k] = value
        if cache is not None:
            cache.mkdir(parents=True, exist_ok=True)
            path = cache / f"{specs[k].key(model_key)}.npy"
            tmp = path.with_name(path.name + f".{os.getpid()}.tmp")
            with open(tmp, "wb") as f:
                np.save(f, value, allow_pickle=False)
            tmp.replace(path)

    with Progress(len(specs), label, enabled=progress) as bar:
        bar.advance(len(specs) - len(todo))
        if not executor and (workers <= 1 or len(todo) <= 1):
            for k in todo:
                store(k, execute(model, specs[k]))
                bar.advance()
        elif todo:
            chunk = max(1, min(16, len(todo) // (4 * max(workers, 1))))
            batches = [todo[i : i + chunk] for i in range(0, len(todo), chunk)]
            with (dask_executor(executor) if executor else ProcessPoolExecutor(max_workers=workers)) as pool:
                futures = {pool.submit(_worker, (dict(settings), [specs[k] for k in b])): b for b in batches}
                try:
                    for fut in as_completed(futures):  # store each batch as it lands: nothing done is lost
                        for k, value in zip(futures[fut], fut.result()):
                            store(k, value)
                        bar.advance(len(futures[fut]))
                except BaseException:
                    for fut in futures:
                        fut.cancel()
                    raise
    return results  # type: ignore[return-value]
