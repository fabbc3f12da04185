"""Type stubs for ``piezolin._native._bench``: benchmark harnesses, not the production API."""

from collections.abc import Callable

__all__ = ["bare_sleep_loop", "callback_loop"]

def bare_sleep_loop(rate_hz: float, n: int, spin_us: float = 0.0) -> dict[str, float]: ...
def callback_loop(
    rate_hz: float, n: int, callback: Callable[[int], object], spin_us: float = 0.0, rust_thread: bool = False
) -> dict[str, float]: ...
