"""What the demos share: the daemon's configuration against a plant process, the plant's
arguments, and the progress display."""

from __future__ import annotations

import sys
from typing import Any

from piezolin import profiles

#: The ``[bus]``, ``[device]`` and ``[daemon]`` tables against a ``piezolin plant`` on 127.0.0.1
#: (``str.format`` keys: port, bus (extra ``[bus]`` lines), device, rate).
LINK = """[bus]
interface = "socketcand"
channel = "can0"
host = "127.0.0.1"
port = {port}
tcp_tune = true
{bus}
{device}
[daemon]
rate_hz = {rate}
startup_timeout_s = 5.0
# The simulated plant is a process on this machine: when a loaded VM deschedules it, its
# heartbeats pause as if the amplifier were gone. 1 s (ten heartbeat periods) rides out such
# stalls; the 0.3 s default, right for hardware, failed the demo on a 0.2 s stall.
heartbeat_timeout_s = 1.0
"""
#: A run of one axis (``LINK``'s keys and amplifier, model, reference).
CFG = LINK + """
[amplifier]
u_min_v = -80.0
u_max_v = 80.0
{amplifier}
[model]
{model}

[reference]
{reference}
"""


def config_text(port: int, profile: str, rate_hz: float, model: str, reference: str, amplifier: str = "") -> str:
    """``CFG`` filled in for one run of the link profile named ``profile`` (its ``[device]``
    table against its simulated node): ``model`` and ``reference`` are the lines of those
    tables, ``amplifier`` extra ``[amplifier]`` lines."""
    device = profiles.get(profile).demo_device(rate_hz)
    return CFG.format(port=port, bus="", device=device, rate=rate_hz, model=model, reference=reference,
                      amplifier=amplifier)


def plant_args(profile: str, rate_hz: float, ideal_plant: bool = False, random_seed: int | None = None) -> list[str]:
    """``piezolin plant`` arguments for the demo's runs (the profile's own, e.g. the piezolin
    profile's ``--rate-hz``, which paces setpoints that queue up while the plant process stalls);
    ``random_seed``: the random actuator of that seed, drawn for ``rate_hz``."""
    random = [] if random_seed is None else ["--random", str(random_seed), "--random-rate-hz", f"{rate_hz:g}"]
    return ["--profile", profile, *(["--ideal"] if ideal_plant else []), *random,
            *profiles.get(profile).demo_plant_args(rate_hz)]


class Progress:
    """A progress bar redrawn in place on a terminal; elsewhere (a CI log) one line per run."""

    def __init__(self, name: str, total_s: float, stream: Any = sys.stderr) -> None:
        self.name, self.total, self.stream = name, total_s, stream
        self.tty = bool(getattr(stream, "isatty", lambda: False)())

    def __call__(self, elapsed: float) -> None:
        if not self.tty:
            return
        frac = min(1.0, elapsed / self.total)
        bar = "#" * int(30 * frac)
        self.stream.write(f"\r  {self.name:28} [{bar:30}] {100 * frac:3.0f} %")
        self.stream.flush()

    def done(self, outcome: Any) -> None:
        self.done_text(outcome.reason)

    def done_text(self, text: str) -> None:
        if self.tty:
            self(self.total)
            self.stream.write(f"  {text}\n")
        else:
            self.stream.write(f"  {self.name:28} {self.total:g} s: {text}\n")
        self.stream.flush()
