"""Fitting the ROM's surfaces: the one kriging fitter (smt's reduced likelihood, the CPU-independent multistart
maximiser, state extraction into ``rom.surfaces.KrigingSurfaces``). Below the full-order models, which fit with it too.
"""
