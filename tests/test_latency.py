"""delayshield.runtime.latency: latency profiles, their measurement and the delay they imply."""

from __future__ import annotations

import json

import numpy as np
import pytest

from delayshield.errors import InvalidInputError
from delayshield.runtime.latency import LatencyProfile, measure_latency, suggest_delay


def _fake_clock(times):
    """A clock returning ``times`` one after the other (fails loudly when exhausted)."""
    ticks = iter(times)
    return lambda: next(ticks)


def _const(latency: float) -> LatencyProfile:
    return LatencyProfile.from_samples([latency])


# --------------------------------------------------------------------------- profile
def test_profile_quantiles_match_numpy():
    rng = np.random.default_rng(7)
    samples = rng.lognormal(mean=-6.0, sigma=0.8, size=1000)
    p = LatencyProfile.from_samples(samples)
    assert np.array_equal(p.samples, samples)
    for field, q in (("p50", 0.5), ("p90", 0.9), ("p99", 0.99), ("p999", 0.999)):
        assert getattr(p, field) == np.quantile(samples, q)
    assert p.max == samples.max()
    assert p.mean == pytest.approx(samples.mean(), rel=1e-15)
    assert p.quantile(0.75) == np.quantile(samples, 0.75)
    assert p.quantile(1.0) == p.max and p.quantile(0.0) == samples.min()
    assert p.errors == 0 and p.n == 1000


def test_profile_small_known_sample():
    p = LatencyProfile.from_samples([0.004, 0.001, 0.003, 0.002], errors=2)
    assert p.p50 == pytest.approx(0.0025)
    assert p.p90 == pytest.approx(0.0037)  # 0.003 + 0.7 * 0.001
    assert p.max == 0.004 and p.mean == pytest.approx(0.0025) and p.errors == 2
    assert p.samples.tolist() == [0.004, 0.001, 0.003, 0.002]  # call order kept
    with pytest.raises(ValueError):
        p.samples[0] = 1.0  # read-only


def test_histogram_is_log_spaced_over_more_than_a_decade():
    samples = np.array([1e-5, 2e-5, 1e-4, 1e-3, 1e-2])
    counts, edges = LatencyProfile.from_samples(samples).histogram
    assert counts.sum() == samples.size
    assert edges[0] == 1e-5 and edges[-1] == 1e-2
    ratios = edges[1:] / edges[:-1]
    assert np.allclose(ratios, ratios[0])  # geometric
    counts, edges = LatencyProfile.from_samples([1e-3, 2e-3, 5e-3, 9e-3]).histogram
    assert counts.sum() == 4 and np.allclose(np.diff(edges), np.diff(edges)[0])  # linear


def test_histogram_with_a_zero_sample_or_equal_samples():
    counts, edges = LatencyProfile.from_samples([0.0, 1e-3, 1.0]).histogram
    assert counts.sum() == 3 and edges[0] == 0.0
    counts, _ = LatencyProfile.from_samples([2e-3] * 5).histogram
    assert counts.sum() == 5


def test_to_dict_is_json_ready():
    p = LatencyProfile.from_samples([0.001, 0.002, 0.010], errors=1)
    d = json.loads(json.dumps(p.to_dict()))
    assert d["n"] == 3 and d["errors"] == 1
    assert d["max"] == 0.010 and d["p50"] == 0.002
    assert d["samples"] == [0.001, 0.002, 0.010]
    assert sum(d["histogram"]["counts"]) == 3
    assert len(d["histogram"]["edges"]) == len(d["histogram"]["counts"]) + 1
    assert "samples" not in p.to_dict(include_samples=False)


@pytest.mark.parametrize("bad", [[], [[0.1, 0.2]], [0.1, np.nan], [0.1, np.inf], [-1e-9],
                                 ["fast"]])
def test_from_samples_rejects_bad_samples(bad):
    with pytest.raises(InvalidInputError):
        LatencyProfile.from_samples(bad)


def test_from_samples_empty_message_and_bad_errors():
    with pytest.raises(InvalidInputError, match="empty"):
        LatencyProfile.from_samples(np.array([]))
    for errors in (-1, 1.5, True):
        with pytest.raises(InvalidInputError, match="errors"):
            LatencyProfile.from_samples([0.1], errors=errors)
    p = _const(0.1)
    for q in (-0.1, 1.1, "0.5"):
        with pytest.raises(InvalidInputError, match="q"):
            p.quantile(q)


# --------------------------------------------------------------------------- suggest_delay
@pytest.mark.parametrize("k", [1, 2, 3, 7, 10, 100])
@pytest.mark.parametrize("period", [0.05, 0.005, 0.1, 1e-3])
def test_latency_of_exactly_k_periods_needs_k(k, period):
    """k * period has round-off (3 * 0.1 = 0.30000000000000004): still k, not k + 1."""
    assert suggest_delay(_const(k * period), period, quantile=1.0) == k
    assert suggest_delay(_const(k * period * (1 + 1e-7)), period, quantile=1.0) == k + 1
    assert suggest_delay(_const(k * period * (1 - 1e-7)), period, quantile=1.0) == k


def test_suggest_delay_boundaries():
    assert suggest_delay(_const(0.1), 0.05, quantile=1.0) == 2
    assert suggest_delay(_const(0.2000001 * 0.5), 0.05, quantile=1.0) == 3  # 2.000001 T
    assert suggest_delay(_const(0.3), 0.1, quantile=1.0) == 3
    assert suggest_delay(_const(0.30000001), 0.1, quantile=1.0) == 4
    assert suggest_delay(_const(0.15), 0.05, quantile=1.0) == 3


@pytest.mark.parametrize("latency", [0.0, 1e-9, 1e-4, 0.0499, 0.05])
def test_tiny_latencies_need_one_period(latency):
    assert suggest_delay(_const(latency), 0.05, quantile=1.0) == 1


def test_suggest_delay_quantile_and_margin():
    samples = np.full(1000, 0.004)
    samples[-1] = 0.5  # one outlier in 1000
    p = LatencyProfile.from_samples(samples)
    assert suggest_delay(p, 0.005, quantile=0.99) == 1
    assert suggest_delay(p, 0.005, quantile=1.0) == 100
    # the default 0.999 quantile interpolates towards the outlier: 0.004 + 0.001 * 0.496
    assert p.p999 == pytest.approx(0.004496)
    assert suggest_delay(p, 0.005) == 1
    assert suggest_delay(p, 0.005, 0.99, margin=0.001) == 1  # exactly 1.0 period
    assert suggest_delay(p, 0.005, 0.99, margin=0.0011) == 2


@pytest.mark.parametrize("kwargs, match", [
    ({"period": 0.0}, "period"), ({"period": -0.05}, "period"), ({"period": np.inf}, "period"),
    ({"period": np.nan}, "period"), ({"period": "0.05"}, "period"),
    ({"period": 0.05, "quantile": 0.0}, "quantile"),
    ({"period": 0.05, "quantile": 1.5}, "quantile"),
    ({"period": 0.05, "margin": -1e-3}, "margin"),
    ({"period": 0.05, "margin": np.inf}, "margin"),
])
def test_suggest_delay_rejects_bad_arguments(kwargs, match):
    with pytest.raises(InvalidInputError, match=match):
        suggest_delay(_const(0.01), **kwargs)


def test_suggest_delay_needs_a_profile():
    with pytest.raises(InvalidInputError, match="LatencyProfile"):
        suggest_delay([0.01], 0.05)  # type: ignore[arg-type]


# --------------------------------------------------------------------------- measure_latency
def test_measure_latency_with_a_fake_clock_is_exact():
    seen = []
    clock = _fake_clock([0.0, 0.25, 1.0, 1.5, 2.0, 2.125, 3.0, 3.0])
    p = measure_latency(lambda x: seen.append(x.tolist()), np.array([[1.0, 2.0], [3.0, 4.0]]),
                        repeats=2, warmup=1, clock=clock)
    assert p.samples.tolist() == [0.25, 0.5, 0.125, 0.0]
    assert p.errors == 0 and p.max == 0.5
    # one untimed warm-up call on the first state, then each state `repeats` times
    assert seen == [[1.0, 2.0], [1.0, 2.0], [1.0, 2.0], [3.0, 4.0], [3.0, 4.0]]


def test_measure_latency_passes_fresh_float_copies():
    state = [1, 2]
    got = []

    def fn(x):
        got.append(x.dtype)
        x[0] = 99.0  # must not leak into the next call

    p = measure_latency(fn, [state], repeats=3, warmup=2, clock=_fake_clock(range(6)))
    assert p.samples.tolist() == [1.0, 1.0, 1.0]
    assert got == [np.float64] * 5 and state == [1, 2]


def test_measure_latency_counts_errors_untimed():
    calls = {"n": 0}

    def flaky(x):
        calls["n"] += 1
        if x[0] < 0:
            raise RuntimeError("solver failed")

    # the clock is read before every call and after each call that returns
    clock = _fake_clock([0.0, 0.1, 1.0, 2.0, 2.3])
    p = measure_latency(flaky, [[1.0], [-1.0], [2.0]], warmup=0, clock=clock)
    assert p.samples.tolist() == pytest.approx([0.1, 0.3])
    assert p.errors == 1 and calls["n"] == 3


def test_measure_latency_warmup_errors_are_ignored():
    calls = []

    def fails_first(x):
        calls.append(1)
        if len(calls) == 1:
            raise RuntimeError("set-up")

    p = measure_latency(fails_first, [[0.0]], warmup=1, clock=_fake_clock([0.0, 2.0]))
    assert p.samples.tolist() == [2.0] and p.errors == 0


def test_measure_latency_all_raise_chains_the_last_exception():
    def broken(x):
        raise ZeroDivisionError(f"at {x[0]}")

    with pytest.raises(InvalidInputError, match="all 4 timed calls") as info:
        measure_latency(broken, [[1.0], [2.0]], repeats=2, clock=_fake_clock(range(10)))
    assert isinstance(info.value.__cause__, ZeroDivisionError)
    assert str(info.value.__cause__) == "at 2.0"


@pytest.mark.parametrize("kwargs, match", [
    ({"repeats": 0}, "repeats"), ({"repeats": -1}, "repeats"), ({"repeats": 1.0}, "repeats"),
    ({"repeats": True}, "repeats"), ({"warmup": -1}, "warmup"), ({"warmup": 0.5}, "warmup"),
])
def test_measure_latency_rejects_bad_counts(kwargs, match):
    with pytest.raises(InvalidInputError, match=match):
        measure_latency(lambda x: None, [[0.0]], **kwargs)


def test_measure_latency_rejects_bad_states_and_fn():
    with pytest.raises(InvalidInputError, match="empty"):
        measure_latency(lambda x: None, [])
    with pytest.raises(InvalidInputError, match="empty"):
        measure_latency(lambda x: None, np.zeros((0, 3)))
    with pytest.raises(InvalidInputError, match=r"\(n, n_x\)"):
        measure_latency(lambda x: None, np.zeros(3))
    with pytest.raises(InvalidInputError, match="callable"):
        measure_latency(None, [[0.0]])  # type: ignore[arg-type]


def test_measure_latency_rejects_a_backwards_clock():
    with pytest.raises(InvalidInputError, match="non-negative"):
        measure_latency(lambda x: None, [[0.0]], warmup=0, clock=_fake_clock([1.0, 0.5]))


def test_measure_latency_progress_bar(capsys):
    p = measure_latency(lambda x: None, np.zeros((3, 2)), repeats=2, progress=True,
                        clock=_fake_clock(np.arange(12.0)))
    assert p.n == 6 and p.samples.tolist() == [1.0] * 6
    assert "latency" in capsys.readouterr().err
