"""Per-thread workspaces of the kriging predictor (``rom.surfaces.KrigingSurfaces.predict_into``).

The surfaces, their checks, storage and predictor are the ROM's data
(``service/rom/surfaces.py``); what a running evaluator adds is scratch memory,
one set per surface and thread.
"""

from __future__ import annotations

import threading
from typing import Iterable

from ..rom.surfaces import KrigingSurfaces, KrigingWorkspace

__all__ = ["ThreadWorkspaces"]

_THREAD = threading.local()


class ThreadWorkspaces:
    """``{id(surface): KrigingWorkspace}`` for ``surfaces``, each the calling thread's own.

    A workspace is scratch (``predict_into`` writes every buffer it reads; ``f[0]``
    stays 1), so one per surface and thread serves every evaluator of that thread
    with the same bits: sessions of one ROM then share them instead of holding
    ~300 kB each on the default ROM (docs/reliability.md, "Hostile peers"). Keyed by
    the surface's shape too, since an id may later belong to another surface.
    """

    __slots__ = ("_shapes",)

    def __init__(self, surfaces: Iterable["KrigingSurfaces"]):
        self._shapes = {id(s): s._shape for s in surfaces}

    def __getitem__(self, key: int) -> KrigingWorkspace:
        shape = self._shapes[key]
        pool = _THREAD.__dict__.setdefault("workspaces", {})
        w = pool.get((key, shape))
        if w is None:
            w = pool[(key, shape)] = KrigingWorkspace(*shape)
        return w
