"""Sweeps on Dask: each chunk a task on a worker process, identical to the in-process sweep, and
a worker killed mid-sweep loses nothing (its task reruns on the other; finished chunks stay)."""

import os
import signal
import time

import numpy as np
import pytest

import tuning

distributed = pytest.importorskip("distributed")

# a short problem (two surfaces, 40-period runs) and 12 chunks of 1 point (enough that the worker
# dies with chunks still to do however fast a chunk runs)
SMALL = dict(surfaces=("flat", "step"), periods=40.0, warm_periods=150.0)
N = 12


@pytest.fixture(scope="module")
def cluster():
    with (
        distributed.LocalCluster(
            n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None, worker_dashboard_address=None
        ) as cl,
        distributed.Client(cl) as client,
    ):
        yield cl, client


def test_dask_sweep_matches_in_process_and_survives_a_killed_worker(cluster, tmp_path):
    cl, client = cluster
    prep = tuning.prepare(tuning.make_problem(**SMALL))
    names, values = tuning.log_grid(ki=(2e3, 2e4, N))
    here, _ = tuning.sweep(prep, names, values, chunk=1, progress=False)
    out = str(tmp_path / "sweep")

    killed = []

    # kill one worker process as soon as the first chunk file appears (its pid asked for now: asked
    # then, a busy worker answers late and the sweep may be over)
    pids = list(client.run(os.getpid).values())

    def killer():
        deadline = time.time() + 300
        while time.time() < deadline and not any(f.startswith("chunk_") for f in os.listdir(out)):
            time.sleep(0.02)
        os.kill(pids[0], signal.SIGKILL)
        killed.append(sum(f.startswith("chunk_") for f in os.listdir(out)))

    import threading

    os.makedirs(out)
    thread = threading.Thread(target=killer, daemon=True)
    thread.start()
    there, stats = tuning.sweep(prep, names, values, chunk=1, out=out, progress=False, client=client)
    thread.join(timeout=5)
    assert killed and killed[0] < N, killed  # the worker died with chunks still to do
    assert stats["computed"] == N
    np.testing.assert_array_equal(there, here)  # same compiled function, same chunks: bit-identical
    assert sorted(f for f in os.listdir(out) if f.startswith("chunk_")) == [f"chunk_{i:05d}.npz" for i in range(N)]
    # the rerun loads every chunk the workers wrote
    again, stats = tuning.sweep(prep, names, values, chunk=1, out=out, progress=False, client=client)
    assert stats == {"computed": 0, "loaded": N}
    np.testing.assert_array_equal(again, here)
