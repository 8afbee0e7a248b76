"""Full-order model plugins and their registry: ``create_model(settings)`` builds
the model named by ``settings["model"]``; ``register_model`` adds third-party
plugins (subclasses of :class:`FullOrderModel` with a unique ``kind``)."""

from __future__ import annotations

from typing import Any, Mapping

from .halfdiamond import HalfDiamondPiston
from .interface import FullOrderModel, ModelInfo
from .openfoam import OpenFoamHalfDiamond, OpenFoamHalfDiamondMovingMesh
from .riccati import RiccatiCircuit
from .segments import MethodOfSegments
from .wing import AgardWing

__all__ = [
    "MODELS",
    "create_model",
    "register_model",
    "FullOrderModel",
    "ModelInfo",
    "HalfDiamondPiston",
    "RiccatiCircuit",
    "AgardWing",
    "MethodOfSegments",
    "OpenFoamHalfDiamond",
    "OpenFoamHalfDiamondMovingMesh",
]

#: registry key (``fom.model`` in configs) -> plugin class
MODELS: dict[str, type[FullOrderModel]] = {}


def register_model(cls: type[FullOrderModel], *, replace: bool = False) -> type[FullOrderModel]:
    """Add a plugin class under its ``kind``; usable as a class decorator.

    Registering a different class under a taken ``kind`` is an error unless ``replace=True``.
    """
    if not (isinstance(cls, type) and issubclass(cls, FullOrderModel)):
        raise TypeError(f"register_model: expected a subclass of FullOrderModel, got {cls!r}")
    kind = getattr(cls, "kind", "")
    if not isinstance(kind, str) or not kind:
        raise ValueError(f"register_model: {cls.__name__} must set a non-empty string class attribute 'kind'")
    taken = MODELS.get(kind)
    if taken is not None and taken is not cls and not replace:
        raise ValueError(
            f"register_model: model '{kind}' is already registered to {taken.__module__}.{taken.__qualname__}; "
            "pass replace=True to override it"
        )
    MODELS[kind] = cls
    return cls


def create_model(settings: Mapping[str, Any]) -> FullOrderModel:
    """Build the full-order model named by ``settings["model"]`` from ``settings`` (validated by the plugin)."""
    if not isinstance(settings, Mapping):
        raise TypeError(f"create_model: settings must be a mapping, got {type(settings).__name__}")
    known = ", ".join(repr(k) for k in sorted(MODELS))
    if "model" not in settings:
        raise ValueError(f"create_model: settings need a 'model' key naming the full-order model (known models: {known})")
    kind = settings["model"]
    cls = MODELS.get(kind) if isinstance(kind, str) else None
    if cls is None:
        raise ValueError(f"create_model: unknown full-order model {kind!r} (known models: {known})")
    return cls(settings)


register_model(HalfDiamondPiston)
register_model(RiccatiCircuit)
register_model(AgardWing)
register_model(MethodOfSegments)
register_model(OpenFoamHalfDiamond)
register_model(OpenFoamHalfDiamondMovingMesh)
