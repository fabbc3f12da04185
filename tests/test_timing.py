"""The benchmark loops over the daemon's scheduler (bench/daemon_latency.py relies on them)."""

import pytest

from piezolin._native import ParameterError
from piezolin._native._bench import bare_sleep_loop, callback_loop


def test_bare_loop_counts_every_deadline() -> None:
    s = bare_sleep_loop(2000.0, 200, 20.0)
    # Each of the 200 deadlines served or missed once, however late the last wake-up (a stall
    # past the end is not more ticks). The scheduler's Rust tests pin this with a fake clock.
    assert s["ticks"] + s["missed"] == 200
    assert s["ticks"] >= 1
    # A served tick is never a whole period late: the deadlines slept through are skipped.
    assert s["max_us"] < 500.0


@pytest.mark.parametrize("rust_thread", [False, True])
def test_callback_loop_calls_once_per_served_tick_in_order(rust_thread: bool) -> None:
    seen: list[int] = []
    s = callback_loop(2000.0, 300, seen.append, 20.0, rust_thread)
    assert len(seen) == s["ticks"] and s["ticks"] + s["missed"] == 300
    assert seen == sorted(set(seen)) and seen[-1] <= 299
    # The call starts after the wake-up, tick by tick: its lateness is never below the wake-up's.
    for call, wake in (("call_p50_us", "p50_us"), ("call_p99_us", "p99_us"), ("call_max_us", "max_us")):
        assert s[call] >= s[wake], (call, s)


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
