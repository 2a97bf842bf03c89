"""Sweeps on Dask: each chunk a task on a worker process, identical to the in-process sweep, and
a worker killed mid-sweep loses nothing (its task reruns on the other; finished chunks stay)."""

import os
import signal
import time

import numpy as np
import pytest

import tuning

distributed = pytest.importorskip("distributed")

# a short problem (two surfaces, 40-period runs) and 6 chunks of 1 point
SMALL = dict(surfaces=("flat", "step"), periods=40.0, warm_periods=150.0)


@pytest.fixture(scope="module")
def cluster():
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                                  worker_dashboard_address=None) as cl, distributed.Client(cl) as client:  # fmt: skip
        yield cl, client


def test_dask_sweep_matches_in_process_and_survives_a_killed_worker(cluster, tmp_path):
    cl, client = cluster
    prep = tuning.prepare(tuning.make_problem(**SMALL))
    names, values = tuning.log_grid(ki=(2e3, 2e4, 6))
    here, _ = tuning.sweep(prep, names, values, chunk=1, progress=False)
    out = str(tmp_path / "sweep")

    killed = []

    # kill one worker process as soon as the first chunk file appears
    def killer():
        deadline = time.time() + 300
        while time.time() < deadline and not any(f.startswith("chunk_") for f in os.listdir(out)):
            time.sleep(0.02)
        pids = list(client.run(os.getpid).values())
        os.kill(pids[0], signal.SIGKILL)
        killed.append(sum(f.startswith("chunk_") for f in os.listdir(out)))

    import threading

    os.makedirs(out)
    thread = threading.Thread(target=killer, daemon=True)
    thread.start()
    there, stats = tuning.sweep(prep, names, values, chunk=1, out=out, progress=False, client=client)
    thread.join(timeout=5)
    assert killed and killed[0] < 6, killed  # the worker died with chunks still to do
    assert stats["computed"] == 6
    np.testing.assert_array_equal(there, here)  # same compiled function, same chunks: bit-identical
    assert sorted(f for f in os.listdir(out) if f.startswith("chunk_")) == [f"chunk_{i:05d}.npz" for i in range(6)]
    # the rerun loads every chunk the workers wrote
    again, stats = tuning.sweep(prep, names, values, chunk=1, out=out, progress=False, client=client)
    assert stats == {"computed": 0, "loaded": 6}
    np.testing.assert_array_equal(again, here)
