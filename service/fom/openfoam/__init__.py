"""OpenFOAM as a full-order model: the seed's chapter 3 airfoil solved with Euler CFD (``rhoCentralFoam``).

Needs Debian's ``openfoam`` package (``make openfoam``); nothing else in the project does.
"""

from .model import OpenFoamHalfDiamond, deconvolve_ramp
from .moving import OpenFoamHalfDiamondMovingMesh
from .solver import OpenFoamMissing, OpenFoamRunError, openfoam_available, openfoam_version

__all__ = ["OpenFoamHalfDiamond", "OpenFoamHalfDiamondMovingMesh", "deconvolve_ramp", "OpenFoamMissing", "OpenFoamRunError", "openfoam_available",
           "openfoam_version"]
