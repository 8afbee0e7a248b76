"""examples/chapter45_studies.py (seed ch. 4-5): the pieces its numbers rest on. A whole run takes tens
of minutes (docs/studies/chapter5.md says how long); these check the ROM surgery and variant A's f_c."""

from __future__ import annotations

import importlib.util
import sys

import numpy as np
import pytest

from aerorom_service.offline.direct import DirectCorrection
from aerorom_service.fom.segments import MethodOfSegments
from aerorom_service.online.evaluator import Simulation, SimulationOptions
from tests.conftest import EXAMPLES


@pytest.fixture(scope="module")
def studies():
    spec = importlib.util.spec_from_file_location("chapter45_studies", EXAMPLES / "chapter45_studies.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # its dataclasses look their module up
    spec.loader.exec_module(mod)
    yield mod
    sys.modules.pop(spec.name, None)


def inputs(N: int = 200):
    t = (np.arange(N) + 1.0) * 1e-3
    return np.array([30.0, -20.0, 15.0]) * np.sin(np.outer(t, [70.0, 180.0, 310.0]))


@pytest.mark.parametrize("ms", [0.9, 1.7])
def test_a_rom_cut_to_one_step_mach_is_that_part_of_the_whole(studies, wing_rom, ms):
    rom, _ = wing_rom
    cut = studies.at_step_machs(rom, [ms])
    assert cut.step_machs.tolist() == [ms] and cut.content_hash not in ("", rom.content_hash)
    q = inputs()
    at_ms = np.full((len(q), 1), ms)
    whole = Simulation(rom, SimulationOptions(blend="1")).run(at_ms, q).outputs
    np.testing.assert_allclose(Simulation(cut).run(at_ms, q).outputs, whole, rtol=1e-12, atol=1e-15)
    elsewhere = np.full((len(q), 1), ms + 0.1)  # the whole ROM blends there; the cut one keeps its only Ms
    r = Simulation(cut).run(elsewhere, q)
    assert np.all(r.weights == 1.0)
    assert not np.allclose(r.outputs, Simulation(rom).run(elsewhere, q).outputs)


def test_variant_a_correction_is_direct_correction_from_the_segments(studies, wing_rom):
    rom, _ = wing_rom
    mos = MethodOfSegments()
    ours, ref = studies.SegmentsCorrection(rom, mos), DirectCorrection(rom, mos)
    q = inputs(40)
    mach = np.linspace(0.4, 2.8, len(q))
    ours.prepare(mach[:20], q[:20])  # the rest is computed on a miss
    a, b = np.empty(len(rom.outputs)), np.empty(len(rom.outputs))
    for M, row in zip(mach, q):
        x = np.concatenate([[M], row])
        for s in range(rom.step_machs.size):
            ours(s, x, a)
            ref(s, x, b)
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=0)
    assert np.any(np.abs(b - 1.0) > 1e-6)


def test_merged_samples_and_subsets(studies):
    x1 = np.array([[0.3, 0, 0, 0], [0.5, 1, 2, 3], [0.9, 0, 0, 0]], dtype=float)
    x2 = np.array([[0.9, 0, 0, 0], [0.95, -1, 2, 0]], dtype=float)

    class C:
        def __init__(self, x):
            self.samples = {"fom": (x, x[:, :3] * 10.0)}

    x, y = studies.merged_samples([C(x1), C(x2)])
    assert len(x) == 4 and np.unique(x, axis=0).shape[0] == 4 and np.array_equal(y, x[:, :3] * 10.0)
    xs, _ = studies.subset(np.concatenate([x1, x2[1:]]), np.zeros((4, 3)), 3)  # both zero points and the first other
    assert xs.tolist() == [x1[0].tolist(), x1[1].tolist(), x1[2].tolist()]


def test_unknown_studies_are_refused(studies):
    with pytest.raises(SystemExit):
        studies.main(["--studies", "ch4,chapter9"])
