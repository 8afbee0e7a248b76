"""Running OpenFOAM programs: where they are, their environment, their logs, their failures."""

from __future__ import annotations

import functools
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np

__all__ = ["OpenFoamMissing", "OpenFoamRunError", "openfoam_available", "openfoam_version", "run_program",
           "read_probes"]

INSTALL_HINT = "install Debian's package with `make openfoam` (apt-get install -y openfoam, about 20 s)"


class OpenFoamMissing(RuntimeError):
    """OpenFOAM's programs are not installed."""


class OpenFoamRunError(RuntimeError):
    """An OpenFOAM program failed or its run diverged; the message has the log's last lines and the run's folder."""

    def __init__(self, message: str, case: Path | None = None, log: Path | None = None):
        super().__init__(message)
        self.case = case
        self.log = log

    def __reduce__(self):  # crosses process pools intact
        return (type(self), (str(self), self.case, self.log))


def _project_dir() -> str:
    return os.environ.get("WM_PROJECT_DIR") or "/usr/share/openfoam"


def openfoam_available() -> bool:
    """True when ``blockMesh`` and ``rhoCentralFoam`` are on the PATH and their ``etc`` folder exists."""
    return all(shutil.which(p) for p in ("blockMesh", "rhoCentralFoam")) and Path(_project_dir(), "etc").is_dir()


@functools.lru_cache(maxsize=1)
def openfoam_version() -> str:
    """The installed version (``1912``), from the project folder's ``etc`` or Debian's package; ``""`` if unknown."""
    try:
        out = subprocess.run(["dpkg-query", "-W", "-f=${Version}", "openfoam"], capture_output=True, text=True,
                             timeout=10)
        if out.returncode == 0 and out.stdout.strip():
            return out.stdout.strip()
    except (OSError, subprocess.SubprocessError):
        pass
    return ""


def _env(case: Path) -> dict[str, str]:
    env = dict(os.environ)
    env["WM_PROJECT_DIR"] = _project_dir()
    env["PWD"] = str(Path(case).resolve())  # OpenFOAM warns on every file access when $PWD is not the cwd
    env.setdefault("OMPI_MCA_btl", "self,vader")
    return env


def run_program(case: Path, program: str, *args: str, timeout: float | None = None) -> Path:
    """Run ``program`` in ``case`` with its output in ``case/log.<program>``; raise with the log's tail on failure."""
    if not openfoam_available():
        raise OpenFoamMissing(f"OpenFOAM is not installed ({program} not found): {INSTALL_HINT}")
    log = case / f"log.{program}"
    with open(log, "w") as out:
        try:
            rc = subprocess.run([program, *args], cwd=case, env=_env(case), stdout=out, stderr=subprocess.STDOUT,
                                timeout=timeout).returncode
        except subprocess.TimeoutExpired:
            rc = "timeout"
    if rc != 0:
        tail = _tail(log, 25)
        what = "diverged or crashed" if program.endswith("Foam") else "failed"
        raise OpenFoamRunError(f"{program} {what} (exit {rc}) in {case}; its folder is kept. Last lines of {log}:\n"
                               f"{tail}", case, log)
    return log


def _tail(path: Path, n: int) -> str:
    try:
        lines = [line for line in path.read_text(errors="replace").splitlines() if line.strip()]
    except OSError:
        return "(no log)"
    return "\n".join(lines[-n:])


def read_probes(case: Path, field: str = "p", name: str = "wallPressure") -> tuple[np.ndarray, np.ndarray]:
    """``(times (N,), values (N, n_probes))`` written by the ``patchProbes`` function object ``name``."""
    root = case / "postProcessing" / name
    files = sorted(root.glob(f"*/{field}"), key=lambda p: float(p.parent.name))
    if not files:
        raise OpenFoamRunError(f"no probe output under {root}", case)
    data = np.concatenate([np.loadtxt(f, comments="#", ndmin=2) for f in files])
    if not np.all(np.isfinite(data)):
        raise OpenFoamRunError(f"the run in {case} diverged: non-finite wall pressures in {root}", case)
    return data[:, 0], data[:, 1:]
