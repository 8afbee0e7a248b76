"""FMI 2.0 co-simulation FMUs that drive a served ROM (``aerorom fmu build``; docs/fmi.md).

Importing this package needs neither pythonfmu nor FMPy; building an FMU
needs pythonfmu (the ``fmi`` extra), and so does running one.
"""

from .build import FmuBuildError, build_fmu, fmu_variables, make_spec, spec_from_catalog, spec_from_rom_file

__all__ = ["FmuBuildError", "build_fmu", "fmu_variables", "make_spec", "spec_from_catalog", "spec_from_rom_file"]
