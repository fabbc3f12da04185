"""Smoke test on the oldest Python that pyproject.toml declares (``make test-oldest-python``):
the package installs there, imports, and its main paths run: identification and compensation
from the Python API, a configuration read, the daemon against the in-process simulated plant
for each link profile, and the report of its record. Not collected by pytest (it runs on
another interpreter, where pytest is not installed)."""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import numpy as np

import piezolin as pl
from piezolin import config, daemon, profiles, report

CFG = """[bus]
interface = "piezolin-sim"
channel = "smoke-{profile}"
ideal = true
profile = "{profile}"

{device}
[daemon]
rate_hz = 1000
startup_timeout_s = 5.0
heartbeat_timeout_s = 1.0

[model]
mode = "compensated"
dp = 1.6
a = 0.9
b = 0.008
gamma = 0.008

[reference]
kind = "sine"
amp = 40.0
freq_hz = 5.0
"""


def main() -> None:
    print(f"piezolin {pl.__version__} on Python {sys.version.split()[0]}")
    model = pl.BoucWen(dp=1.6, a=0.9, b=0.008, gamma=0.008)
    u = 80.0 * np.sin(2 * np.pi * np.arange(3000) / 1000.0)
    fit = pl.identify(u, model.simulate(u))
    assert fit.usable and abs(fit.model.dp - 1.6) < 1e-3, fit.report()
    yr = 60.0 * np.sin(2 * np.pi * np.arange(2000) / 1000.0)
    y = model.simulate(pl.Compensator(fit.model, u_min=-80.0, u_max=80.0).compensate(yr))
    assert np.max(np.abs(y - yr)) < 0.05, np.max(np.abs(y - yr))
    with tempfile.TemporaryDirectory() as tmp:
        for name in profiles.names():
            path = Path(tmp) / f"{name}.toml"
            path.write_text(CFG.format(profile=name, device=profiles.get(name).demo_device(1000.0)))
            record = Path(tmp) / f"{name}.npz"
            out = daemon.run(config.load(path), duration_s=1.2, record_path=str(record))
            assert out.exit_code == 0, out.reason
            m = report.metrics(report.load_run(record), 5.0)
            print(f"  {name} profile: {out.stats['ticks']} ticks, compensated loop {m.hysteresis_percent:.2f} %")
            assert m.hysteresis_percent < 5.0, m
    print("smoke test passed")


if __name__ == "__main__":
    main()
