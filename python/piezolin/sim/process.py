"""``piezolin plant`` as a separate process on 127.0.0.1, for the demo, the tests and the
benchmarks."""

from __future__ import annotations

import re
import signal
import subprocess
import sys

from piezolin.sim.socketcand import LOOPBACK

_LISTENING = re.compile(rf"listening on {re.escape(LOOPBACK)}:(\d+)")


class PlantProcess:
    """Starts ``piezolin plant --port 0 ARGS…`` and returns once it is ready: when it has
    printed the line naming the port it listens on (``port``). ``stop()`` (or leaving the
    ``with`` block) ends it with SIGTERM, killing it if it has not ended 10 s later.

    ``max_seconds``: the plant stops by itself after this long, should its parent die."""

    def __init__(self, *args: str, max_seconds: float | None = None) -> None:
        cmd = [sys.executable, "-m", "piezolin", "plant", "--port", "0", *args]
        if max_seconds is not None:
            cmd += ["--max-seconds", str(max_seconds)]
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        assert self.proc.stdout is not None and self.proc.stderr is not None
        line = self.proc.stdout.readline()  # blocks until the plant is listening or has exited
        ready = _LISTENING.search(line)
        if ready is None:
            self.stop()
            raise RuntimeError(f"the plant did not start: {line}{self.proc.stderr.read()}")
        self.port = int(ready.group(1))

    def __enter__(self) -> PlantProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def stop(self) -> int:
        """Ends the plant (if still running); its exit code."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)
        return self.proc.returncode
