"""Where full-order runs go: the local process pool and a Dask cluster (on loopback) give the same bits."""

from __future__ import annotations

import numpy as np
import pytest

from aerorom_service.campaign.runner import RunError, RunSpec, run_all

PISTON = {"model": "piston-halfdiamond", "n_panels": 20}
SPECS = [RunSpec("step", (("mach", 8.0),), mode=k, sign=s, n_steps=30) for k in range(3) for s in (1.0, -1.0)] + [
    RunSpec("sinusoid", (("mach", 6.5),), amplitudes=(10.0, 5.0, 2.0), omegas=(300.0, 500.0, 700.0), n_steps=50)]


@pytest.fixture(scope="module")
def dask_scheduler():
    distributed = pytest.importorskip("distributed")
    cluster = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=False, host="127.0.0.1",
                                       scheduler_port=0, dashboard_address=None, protocol="tcp://")
    assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
    yield cluster.scheduler_address
    cluster.close()


def test_dask_cluster_gives_the_same_bits_as_the_process_pool(dask_scheduler, tmp_path):
    local = run_all(PISTON, SPECS, workers=2, cache_dir=tmp_path / "local")
    served = run_all(PISTON, SPECS, workers=2, cache_dir=tmp_path / "dask", executor=dask_scheduler)
    assert len(served) == len(SPECS)
    for a, b in zip(local, served):
        np.testing.assert_array_equal(a, b)
    assert len(list((tmp_path / "dask").glob("*.npy"))) == len(SPECS)  # cached as they landed


def test_the_cluster_resumes_from_the_cache(dask_scheduler, tmp_path):
    first = run_all(PISTON, SPECS[:3], cache_dir=tmp_path)
    again = run_all(PISTON, SPECS, workers=2, cache_dir=tmp_path, executor=dask_scheduler)
    for a, b in zip(first, again):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("address, match", [("localhost:1", "scheduler address"),
                                            ("tcp://127.0.0.1:9", "cannot reach")])
def test_a_bad_or_unreachable_scheduler_is_a_clear_error(address, match, tmp_path):
    pytest.importorskip("distributed")
    with pytest.raises(RunError, match=match):
        run_all(PISTON, SPECS, workers=2, cache_dir=tmp_path, executor=address)
