"""Error assessment of a ROM against its truth model (seed sec. 2.6.2, ch. 3): ``aerorom assess``.

``core`` runs the test cases (Latin-hypercube sinusoids, or one-parameter
sweeps), ``figures`` draws them in the seed's manner and ``report`` writes the
report folder (``report.md``, ``results.json``, PNG figures); ``cli`` is the
command line.
"""

from .core import Assessment, assess, load_target

__all__ = ["Assessment", "assess", "load_target"]
