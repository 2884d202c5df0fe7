"""delayshield.runtime.stages: the slow stage's executors, their warm-up, dead workers and the
inline time limit. The process tests run on the real clock and assert no timing: each run
ends on an event (a file the nominal writes, or the stage giving up), with a step budget
far beyond what the event needs."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from _workers import KillsItsWorker
from delayshield.errors import DegradedRunWarning, NominalStageError, NominalTimeoutError
from delayshield.runtime import Runtime, RuntimeConfig, SimulatedPlant
from delayshield.runtime.stages import TimeLimitedCall
from delayshield.systems import unicycle


def test_a_killed_worker_is_recorded_failed_replaced_and_bounded(tmp_path, unicycle_system,
                                                                 unicycle_barrier):
    """Issue 18: a worker killed with SIGKILL stalled the slow stage for good (3 nominal
    computations in 200 steps, fallback on 198, no failure recorded). Now its computation
    is recorded failed with the signal and a fresh worker takes its place, warms up and
    delivers; when that one dies too (``max_worker_restarts=1``) the run stops with a clear
    error and the record so far."""
    nominal = KillsItsWorker(str(tmp_path), at=3, once=False)  # every worker, at call 3
    cfg = RuntimeConfig(period=0.01, nominal_delay=2, workers=1, executor="process",
                        max_worker_restarts=1)
    rt = Runtime(unicycle_system, unicycle_barrier, nominal, cfg, fallback=unicycle.nominal)
    with pytest.raises(NominalStageError, match="max_worker_restarts = 1") as info:
        rt.run(SimulatedPlant(unicycle_system, unicycle.X0), 100_000)
    tel = info.value.telemetry
    assert tel.stop_reason == "worker_error" and tel.worker_restarts == 1
    # each worker: warm-up (call 1), one computation (call 2), killed in call 3
    delivered = {"on_time", "late"}  # which of the two depends on the machine's load
    status = tel.nominal_status.tolist()
    assert [s in delivered for s in status] == [True, False, True, False]
    assert status[1] == status[3] == "failed"
    assert "was killed by SIGKILL" in tel.nominal_errors[0]
    assert "replaced: restart 1 of at most 1" in tel.nominal_errors[0]
    assert "not replaced" in tel.nominal_errors[1]
    assert tel.summary()["worker_restarts"] == 1 and not tel.verdict().completed


def test_process_workers_are_warmed_up_before_instant_0(tmp_path, unicycle_system,
                                                        unicycle_barrier):
    """The warm-up is each worker's first call (``KillsItsWorker`` counts it): with
    ``at=1`` the worker dies in it, and the run refuses to start, naming the warm-up."""
    nominal = KillsItsWorker(str(tmp_path), at=1)
    cfg = RuntimeConfig(period=0.01, nominal_delay=2, workers=2, executor="process")
    rt = Runtime(unicycle_system, unicycle_barrier, nominal, cfg, fallback=unicycle.nominal)
    with pytest.raises(NominalStageError, match="warm-up: a worker process was killed by "
                                                "SIGKILL"):
        rt.run(SimulatedPlant(unicycle_system, unicycle.X0), 10)


# ------------------------------------------------------------------------ TimeLimitedCall

def test_time_limited_call_abandons_a_stuck_call_and_refuses_until_it_returns():
    release = threading.Event()
    entered = []

    def fn(x):
        entered.append(x)
        if x == "stick":
            release.wait()
        return x

    call = TimeLimitedCall(fn, 0.5)  # ample for a trivial call on a loaded machine
    assert call("a") == "a"
    with pytest.raises(NominalTimeoutError, match=r"did not return within 0\.5 s"):
        call("stick")
    with pytest.raises(NominalTimeoutError, match="has not returned yet"):
        call("b")
    assert entered == ["a", "stick"]  # never entered twice at once
    release.set()
    for _ in range(1000):  # the stuck call returns; then calls go through again
        if call._stuck is None or call._stuck.done.is_set():
            break
        time.sleep(0.01)
    assert call("c") == "c" and call.timeouts == 2
    call.close()


def test_time_limited_call_reraises_and_runs_inline_without_a_limit():
    def fn(x):
        raise ValueError(f"bad {x}")

    with pytest.raises(ValueError, match="bad 1"):
        TimeLimitedCall(fn, 1.0)(1)
    caller = []
    TimeLimitedCall(lambda x: caller.append(threading.current_thread()), None)(0)
    assert caller == [threading.current_thread()]


def test_simulated_compute_time_must_return_seconds(unicycle_system, unicycle_barrier):
    """Issue 18: a compute-time model returning a string raised a raw TypeError."""
    from delayshield.errors import InvalidTypeError

    class Words:
        def sample(self, rng):
            return "fast"

    cfg = RuntimeConfig(period=0.05, executor="simulated", nominal_compute_time=Words())
    rt = Runtime(unicycle_system, unicycle_barrier, unicycle.nominal, cfg)
    with pytest.raises(InvalidTypeError, match=r"nominal_compute_time.sample\(rng\) must "
                                               "return a number of seconds, got 'fast'"):
        rt.run(SimulatedPlant(unicycle_system, unicycle.X0), 5)
    assert np.isfinite(unicycle.X0).all()


def test_a_slow_first_call_is_paid_before_instant_0(unicycle_system, unicycle_barrier):
    """Issue 18: a torch policy's first call took ~15 s in each fresh worker; the run spent
    291 of 300 steps on the fallback and said only ``safe: true``. The warm-up pays the
    first call before instant 0 (its time is in the telemetry); without it (timeout 0) the
    verdict now says what happened."""

    class FirstCallSlow:
        def __init__(self, seconds):
            self.seconds, self.calls = seconds, 0

        def __call__(self, x):
            self.calls += 1
            if self.calls == 1:
                time.sleep(self.seconds)  # loading weights, JIT, a first inference
            return unicycle.nominal(x)

    cfg = RuntimeConfig(period=0.01, nominal_delay=2, executor="thread")
    rt = Runtime(unicycle_system, unicycle_barrier, FirstCallSlow(0.3), cfg,
                 fallback=unicycle.nominal, backend="python")
    tel = rt.run(SimulatedPlant(unicycle_system, unicycle.X0), 5)
    assert tel.warmup_time >= 0.3  # the slow call ran before instant 0
    cold = RuntimeConfig(period=0.01, nominal_delay=2, executor="thread", warmup_timeout=0)
    rt = Runtime(unicycle_system, unicycle_barrier, FirstCallSlow(5.0), cold,
                 fallback=unicycle.nominal, backend="python")
    with pytest.warns(DegradedRunWarning, match="never delivered"):
        tel = rt.run(SimulatedPlant(unicycle_system, unicycle.X0), 20)
    assert tel.warmup_time == 0 and tel.safe
    assert tel.verdict().degraded and (tel.proposal_source == "backup_policy").all()


class _CountsConcurrentEntries:
    """A nominal that records how many threads are inside it at once (it waits a little
    inside, so overlapping calls overlap; the property checked needs no timing)."""

    def __init__(self):
        self.inside = 0
        self.most = 0
        self.calls = 0
        self._lock = threading.Lock()

    def __call__(self, x):
        with self._lock:
            self.inside += 1
            self.most = max(self.most, self.inside)
            self.calls += 1
        time.sleep(0.002)
        with self._lock:
            self.inside -= 1
        return np.zeros(1)


@pytest.mark.parametrize("reentrant", [False, True])
def test_thread_workers_enter_the_nominal_one_at_a_time_unless_it_is_reentrant(reentrant):
    """One CasADi solver object (nlpsol, Opti) called from two threads at once crashes the
    process (a SIGSEGV inside IPOPT: the thread executor's MPC crashed 2 runs of 3 with 8
    workers). By default the thread executor's workers enter the nominal one at a time;
    ``RuntimeConfig(nominal_reentrant=True)`` lets them in together. All computations
    are delivered either way."""
    from delayshield.runtime.stages import make_stage

    nominal = _CountsConcurrentEntries()
    stage = make_stage("thread", nominal, 1, workers=4, reentrant=reentrant)
    try:
        for k in range(16):
            stage.submit(np.zeros(3), k + 2, k, 0.0)
        done: list = []
        deadline = time.monotonic() + 60  # an event budget, not a timing assertion
        while len(done) < 16 and time.monotonic() < deadline:
            done += stage.poll(float("inf"))
            time.sleep(0.001)
    finally:
        stage.close()
    assert len(done) == 16 and all(o.error is None for o in done) and nominal.calls == 16
    if not reentrant:
        assert nominal.most == 1
    assert RuntimeConfig(period=0.01, workers=4).nominal_reentrant is False
    with pytest.raises(Exception, match="nominal_reentrant must be True or False"):
        RuntimeConfig(period=0.01, nominal_reentrant=1)
