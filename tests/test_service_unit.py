"""``examples/piezolin.service`` (the unit systemd checks, and the keys it must have), and output
fit for the journal: no carriage-return redraws where stderr is not a terminal."""

from __future__ import annotations

import configparser
import io
import os
import pty
import select
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
from test_daemon import write_cfg

from piezolin.demo.runs import Progress

UNIT = Path(__file__).resolve().parent.parent / "examples" / "piezolin.service"


def unit_keys() -> configparser.RawConfigParser:
    parser = configparser.RawConfigParser(strict=False, interpolation=None, comment_prefixes=("#", ";"))
    parser.optionxform = str  # type: ignore[assignment,method-assign]
    parser.read_string(UNIT.read_text())
    return parser


def test_the_unit_has_what_an_unattended_run_needs() -> None:
    u = unit_keys()
    s = u["Service"]
    assert (s["Type"], s["NotifyAccess"]) == ("notify", "main")
    assert s["ExecStart"] == "piezolin run /etc/piezolin/piezolin.toml --rt"
    assert s["WatchdogSec"] == "5s" and s["Restart"] == "on-failure"
    assert set(s["RestartPreventExitStatus"].split()) == {"2", "3"}  # configuration, start-up: no fault loop
    assert int(u["Unit"]["StartLimitBurst"]) <= 5
    assert s["LimitRTPRIO"] == "80" and s["LimitMEMLOCK"] == "infinity" and s["CPUAffinity"]
    for key, value in (("NoNewPrivileges", "yes"), ("ProtectSystem", "strict"), ("RestrictRealtime", "no"),
                       ("RuntimeDirectory", "piezolin"), ("StateDirectory", "piezolin")):
        assert s[key] == value, key
    assert "AF_CAN" in s["RestrictAddressFamilies"] and "AF_UNIX" in s["RestrictAddressFamilies"]
    assert "PYTHONUNBUFFERED=1" in s["Environment"]


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze is not installed")
def test_systemd_verifies_the_unit(tmp_path: Path) -> None:
    # As installed: `piezolin` where this test's interpreter has it (verify checks it exists).
    exe = Path(sys.executable).with_name("piezolin")
    assert exe.exists(), exe
    unit = tmp_path / "piezolin.service"
    unit.write_text(UNIT.read_text().replace("ExecStart=piezolin ", f"ExecStart={exe} "))
    r = subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "piezolin.service" not in r.stderr, r.stderr  # no warning about our unit


def sim_cfg(tmp_path: Path) -> Path:
    return write_cfg(tmp_path / "c.toml", bus='interface = "piezolin-sim"\nchannel = "journal"\nideal = true')


def test_run_writes_no_carriage_returns_when_stderr_is_not_a_terminal(tmp_path: Path) -> None:
    r = subprocess.run([sys.executable, "-m", "piezolin", "run", str(sim_cfg(tmp_path)), "--duration", "1.5"],
                       capture_output=True, text=True, timeout=120)  # no --quiet: the status line would be due
    assert r.returncode == 0, r.stderr
    assert "\r" not in r.stderr and "\r" not in r.stdout
    assert r.stderr.splitlines()[-1] == "piezolin run: operational"


def test_run_redraws_its_status_line_on_a_terminal(tmp_path: Path) -> None:
    master, slave = pty.openpty()
    proc = subprocess.Popen([sys.executable, "-m", "piezolin", "run", str(sim_cfg(tmp_path)), "--duration", "1.5"],
                            stdout=subprocess.PIPE, stderr=slave, text=True)
    os.close(slave)
    seen = b""
    end = time.monotonic() + 120
    try:
        while time.monotonic() < end:
            if select.select([master], [], [], 0.5)[0]:
                try:
                    chunk = os.read(master, 65536)
                except OSError:  # the terminal's other end closed: the daemon exited
                    break
                if not chunk:
                    break
                seen += chunk
            elif proc.poll() is not None:
                break
        proc.communicate(timeout=60)
    finally:
        os.close(master)
        if proc.poll() is None:
            proc.kill()
            proc.communicate(timeout=30)
    assert proc.returncode == 0
    assert b"\r1000 Hz  ticks " in seen


class Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_progress_redraws_on_a_terminal_only() -> None:
    log = io.StringIO()
    p = Progress("calibration", 10.0, stream=log)
    for t in (1.0, 5.0, 10.0):
        p(t)
    p.done_text("recorded")
    assert log.getvalue() == "  calibration                  10 s: recorded\n"
    term = Terminal()
    p = Progress("calibration", 10.0, stream=term)
    p(5.0)
    p.done_text("recorded")
    assert term.getvalue().startswith("\r  calibration") and term.getvalue().endswith("100 %  recorded\n")
