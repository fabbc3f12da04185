"""The benchmark loops over the daemon's scheduler (bench/daemon_latency.py relies on them)."""

import pytest

from piezolin._native import ParameterError
from piezolin._native._bench import bare_sleep_loop, callback_loop


def test_bare_loop_counts_every_deadline() -> None:
    s = bare_sleep_loop(2000.0, 200, 20.0)
    assert s["ticks"] + s["missed"] == 200
    assert 0 <= s["p50_us"] <= s["p99_us"] <= s["max_us"] < 500.0  # capped below one period by skipping


@pytest.mark.parametrize("rust_thread", [False, True])
def test_callback_loop_calls_once_per_served_tick_in_order(rust_thread: bool) -> None:
    seen: list[int] = []
    s = callback_loop(2000.0, 300, seen.append, 20.0, rust_thread)
    assert len(seen) == s["ticks"] and s["ticks"] + s["missed"] == 300
    assert seen == sorted(set(seen)) and seen[-1] <= 299
    assert s["call_p50_us"] >= 0 and s["call_max_us"] >= s["call_p99_us"]


@pytest.mark.parametrize("rust_thread", [False, True])
def test_callback_exception_ends_the_loop_and_is_raised(rust_thread: bool) -> None:
    calls: list[int] = []

    def boom(i: int) -> None:
        calls.append(i)
        if len(calls) == 5:
            raise RuntimeError(f"send failed at tick {i}")

    with pytest.raises(RuntimeError, match="send failed at tick"):
        callback_loop(2000.0, 1000, boom, 0.0, rust_thread)
    assert len(calls) == 5


def test_bad_rates_are_refused_naming_the_value() -> None:
    with pytest.raises(ParameterError, match="rate_hz must be > 0, got 0"):
        bare_sleep_loop(0.0, 10)
    with pytest.raises(ParameterError, match="spin_us must be >= 0, got -1"):
        callback_loop(1000.0, 10, print, -1.0)
