"""Batches made ahead in forked children: the same batches, in order, errors reported, no leftovers."""
from __future__ import annotations

import os
import time

import numpy as np
import pytest

from anytalk_rt.train_distill.student.prefetch import BatchPrefetcher, BatchWorkerError, prefetch_supported

pytestmark = pytest.mark.skipif(not prefetch_supported(), reason="needs fork()")


def _make(step: int) -> dict:
    """A step's 'batch': its own random stream, plus the process that made it."""
    return {"x": np.random.default_rng([3, step]).standard_normal(1000), "pid": os.getpid()}


@pytest.mark.parametrize("workers", [1, 3])
def test_children_make_the_same_batches_in_order(workers):
    with BatchPrefetcher(_make, start=5, workers=workers) as pf:
        got = [pf.get(s) for s in range(5, 17)]
    for s, b in zip(range(5, 17), got):
        np.testing.assert_array_equal(b["x"], _make(s)["x"])
    pids = {b["pid"] for b in got}
    assert os.getpid() not in pids and len(pids) == workers  # really made in the children


def test_steps_must_be_consecutive():
    with BatchPrefetcher(_make, start=0) as pf:
        pf.get(0)
        with pytest.raises(ValueError, match="expected step 1, got 3"):
            pf.get(3)


def test_a_failing_batch_is_reported_with_its_step():
    def make(step):
        if step == 2:
            raise OSError("disk gone")
        return step

    with BatchPrefetcher(make, start=0) as pf:
        assert [pf.get(0), pf.get(1)] == [0, 1]
        with pytest.raises(BatchWorkerError, match="making batch 2 failed: OSError: disk gone"):
            pf.get(2)


def test_a_dead_child_is_reported_not_waited_for():
    def make(step):
        if step == 1:
            os._exit(7)  # the child dies without a word (as when the OOM killer takes it)
        return step

    with BatchPrefetcher(make, start=0) as pf:
        assert pf.get(0) == 0
        t0 = time.monotonic()
        with pytest.raises(BatchWorkerError, match="batch worker 0 died .exit code 7. before step 1"):
            pf.get(1)
        assert time.monotonic() - t0 < 10


def test_close_stops_children_blocked_on_a_full_pipe():
    pf = BatchPrefetcher(_make, start=0, workers=2)
    time.sleep(0.3)  # both children make a batch and block sending it
    procs = list(pf._procs)
    pf.close()
    assert all(not p.is_alive() for p in procs)
    pf.close()  # idempotent
