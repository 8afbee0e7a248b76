"""Helpers shared by the test modules: bit-for-bit comparisons, input schedules, small CLI drivers.

One definition each (they were copied into up to seven modules). Service and
router processes are in :mod:`tests.service_helpers`; fixtures in
:mod:`tests.conftest`.
"""

from __future__ import annotations

import argparse
import struct

import numpy as np


def same_bits(a, b) -> bool:
    """``a`` and ``b`` as float64 arrays have the same shape and the same bits (NaNs and signed zeros included)."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    return a.shape == b.shape and np.array_equal(a.view(np.uint64), b.view(np.uint64))


def float_bits(x: float) -> int:
    """The IEEE-754 bits of one float64, as an integer."""
    return struct.unpack("<Q", struct.pack("<d", x))[0]


def array_bytes(a) -> bytes:
    """The bytes of ``a`` as a C-ordered float64 array (equal bytes: equal bits)."""
    return np.ascontiguousarray(a, dtype=np.float64).tobytes()


def hypersonic_schedule(n: int, seed: int, *, q1_out_of_box: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Mach 5.5 -> 8.6 across both of ``hypersonic_small``'s step-response Machs (once out of the box, Mach 9.4 at
    step n // 3) and modal inputs (n, 3); ``q1_out_of_box`` also puts q1 = 75 at step n // 2."""
    rng = np.random.default_rng(seed)
    mach = np.linspace(5.5, 8.6, n)
    mach[n // 3] = 9.4  # outside the box: flagged, clamped
    q = np.column_stack([40 * np.sin(np.arange(n) / 7.0), rng.uniform(-20, 20, n), rng.uniform(-25, 25, n)])
    if q1_out_of_box:
        q[n // 2, 0] = 75.0  # q1 outside the box
    return mach, q


def fmu_cli(argv: list[str]) -> int:
    """``aerorom ARGV`` for the ``fmu`` subcommand, through its own parser (as wired into the main CLI)."""
    from aerorom_service.fmi.cli import add_fmu_parser

    p = argparse.ArgumentParser(prog="aerorom")
    add_fmu_parser(p.add_subparsers(dest="command", required=True))
    args = p.parse_args(argv)
    return args.func(args)
