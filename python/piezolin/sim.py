"""The simulated amplifier-and-cantilever plant: offline, on the bus in-process, and as a
separate process serving the socketcand protocol on 127.0.0.1.

- ``Plant``: the Rust plant (DAC → HV amplifier → cantilever → sensor), ``run`` offline.
- ``PlantNode``: the amplifier's side of the CAN protocol around a ``Plant``, with fault
  injection; transport-free (``handle(msg, now)`` and ``poll(now)`` return frames to send).
- ``VirtualPlant``: a ``PlantNode`` on python-can's in-process ``virtual`` bus, answering each
  frame on delivery.
- ``SocketcandServer``: a ``PlantNode`` behind a socketcand-protocol TCP server on 127.0.0.1,
  which python-can's ``socketcand`` interface connects to as to a real socketcand daemon.
"""

from __future__ import annotations

import logging
import queue
import random
import selectors
import socket
import threading
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import numpy as np
import numpy.typing as npt
from can.interfaces.virtual import VirtualBus

from piezolin import protocol as proto
from piezolin._native import BoucWen, ParameterError
from piezolin._native import Plant as _NativePlant

log = logging.getLogger("piezolin.sim")
FloatArray = npt.NDArray[np.float64]

#: Keyword arguments of ``Plant``; what is left out keeps the default plant's value (the
#: Rust ``PlantParams::default``, documented there with where each value comes from).
PLANT_KEYS = (
    "dac_full_scale_v", "amp_gain", "amp_bandwidth_hz", "amp_slew_v_per_s", "amp_limit_v", "overvoltage_v",
    "watchdog_s", "watchdog_ramp_v_per_s", "model", "creep", "lag_tau_s", "bending", "noise_um", "offset_um",
    "resolution_um", "seed",
)
#: Settings that turn the plant into the bare hysteresis behind the DAC.
IDEAL: dict[str, Any] = {
    "amp_bandwidth_hz": float("inf"),
    "amp_slew_v_per_s": float("inf"),
    "creep": [],
    "lag_tau_s": 0.0,
    "noise_um": 0.0,
    "resolution_um": 0.0,
}


class Plant:
    """The simulated plant. Keyword arguments: see ``PLANT_KEYS``; ``model`` may be a
    ``BoucWen`` or a dict of its parameters, ``creep`` a list of ``(gain, tau_s)`` or of
    ``{"gain":, "tau_s":}``, ``bending`` ``(freq_hz, damping)`` or a dict, or None."""

    def __init__(self, **params: Any) -> None:
        unknown = set(params) - set(PLANT_KEYS)
        if unknown:
            raise ParameterError(f"unknown plant parameter(s): {', '.join(sorted(unknown))}")
        p = dict(params)
        if isinstance(p.get("model"), dict):
            p["model"] = BoucWen.from_dict(p["model"])
        if p.get("creep") is not None:
            p["creep"] = [(m["gain"], m["tau_s"]) if isinstance(m, dict) else tuple(m) for m in p["creep"]]
        if isinstance(p.get("bending"), dict):
            p["bending"] = (p["bending"]["freq_hz"], p["bending"]["damping"])
        self.params = p
        self._p = _NativePlant(**p)

    @classmethod
    def from_toml(cls, path: str | Path, **overrides: Any) -> Plant:
        """Reads a ``[plant]`` table (keys as the keyword arguments, ``[plant.model]``,
        ``[[plant.creep]]``, ``[plant.bending]``)."""
        path = Path(path)
        data = tomllib.loads(path.read_text())
        table = data.get("plant")
        if not isinstance(table, dict):
            raise ParameterError(f"{path}: no [plant] table")
        try:
            return cls(**{**table, **overrides})
        except ParameterError as e:
            raise ParameterError(f"{path}: {e}") from e

    def run(self, u_v: npt.ArrayLike, fs: float) -> FloatArray:
        """Offline: each voltage [V] held for 1/fs [s] as a DAC code; sensor readings [µm]."""
        return self._p.run(u_v, fs)

    def step(self, u_v: float, dt_s: float) -> float:
        """One sample of voltage [V] held for dt_s [s]; the sensor reading [µm]."""
        return self._p.step(u_v, dt_s)

    @property
    def native(self) -> _NativePlant:
        return self._p

    @property
    def voltage_v(self) -> float:
        return self._p.voltage_v

    @property
    def y_true_um(self) -> float:
        return self._p.y_true_um

    @property
    def true_model(self) -> BoucWen:
        return self._p.model


@dataclass
class Faults:
    """Fault injection for the plant on the bus. Times are seconds since the node started."""

    #: Fraction of outgoing frames silently dropped.
    drop_fraction: float = 0.0
    #: Fraction of outgoing displacement frames sent with a wrong length.
    corrupt_fraction: float = 0.0
    #: Heartbeats stop after this time.
    heartbeat_stop_s: float | None = None
    #: An EMCY is sent at this time.
    emcy_at_s: float | None = None
    #: Sensor dropouts: no displacement frames within these (start, end) windows.
    dropout: list[tuple[float, float]] = field(default_factory=list)
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("drop_fraction", "corrupt_fraction"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ParameterError(f"{name} must be between 0 and 1, got {v}")
        for a, b in self.dropout:
            if not b > a:
                raise ParameterError(f"dropout window must have end > start, got ({a}, {b})")


class PlantNode:
    """The amplifier's side of the protocol around a ``Plant``: starts on NMT start, applies
    setpoints, answers each ``displacement_every``-th with a displacement frame, sends
    heartbeats every ``heartbeat_s``, a monitor frame (output voltage, status) every
    ``monitor_s`` while setpoints arrive and with each heartbeat, and EMCY (over-voltage,
    saturation, watchdog).

    The displacement frame answering setpoint k carries the reading taken when setpoint k
    arrived: the response to setpoint k−1, held until then (as a real sensor sampled on the
    setpoint's arrival would see it)."""

    def __init__(
        self,
        plant: Plant,
        node_id: int = proto.DEFAULT_NODE_ID,
        heartbeat_s: float = 0.1,
        displacement_every: int = 1,
        monitor_s: float = 0.01,
        faults: Faults | None = None,
        now: float | None = None,
    ) -> None:
        if heartbeat_s <= 0:
            raise ParameterError(f"heartbeat_s must be > 0, got {heartbeat_s}")
        if displacement_every < 1:
            raise ParameterError(f"displacement_every must be >= 1, got {displacement_every}")
        if not monitor_s > 0:
            raise ParameterError(f"monitor_s must be > 0, got {monitor_s}")
        self.plant = plant
        self.codec = proto.Codec(node_id)
        self.rx = proto.Receiver(self.codec)
        self.heartbeat_s = heartbeat_s
        self.displacement_every = displacement_every
        self.monitor_s = monitor_s
        self.faults = faults or Faults()
        self._rng = random.Random(self.faults.seed)
        t = time.monotonic() if now is None else now
        self.t0 = t
        self._t_last = t
        self._next_heartbeat = t
        self._next_monitor = t
        self.state = proto.STATE_PRE_OPERATIONAL
        self._last_status = 0
        self._emcy_sent = False
        self.setpoints = 0

    def _advance(self, now: float) -> None:
        dt = now - self._t_last
        if dt > 0:
            self.plant.native.advance(dt)
            self._t_last = now

    def handle(self, msg: can.Message, now: float) -> list[can.Message]:
        """Frames to send in answer to ``msg`` received at ``now`` (monotonic seconds)."""
        frame = self.rx.accept(msg)
        out: list[proto.Frame] = []
        if isinstance(frame, proto.Nmt) and frame.node in (0, self.codec.node_id):
            self._advance(now)
            if frame.command == proto.NMT_START:
                self.plant.native.enable(True)
                self.state = proto.STATE_OPERATIONAL
                self.rx.reset_sequence()
            elif frame.command == proto.NMT_STOP:
                self.plant.native.enable(False)
                self.state = proto.STATE_STOPPED
            out.append(proto.Heartbeat(self.state))
        elif isinstance(frame, proto.Setpoint) and self.state == proto.STATE_OPERATIONAL:
            self._advance(now)
            self.plant.native.set_code(frame.codes[0])
            y_um = self.plant.native.advance(0.0)
            self.setpoints += 1
            if self.setpoints % self.displacement_every == 0 and not self._in_dropout(now):
                out.append(proto.Displacement((round(y_um * 1000.0),), frame.seq))
            if now >= self._next_monitor:
                self._next_monitor = max(self._next_monitor + self.monitor_s, now)
                out.append(self._monitor())
        return self._emit(out, now)

    def poll(self, now: float) -> list[can.Message]:
        """Frames due at ``now``: heartbeats, monitor, EMCY on a status change or injection."""
        self._advance(now)
        out: list[proto.Frame] = []
        t = now - self.t0
        if now >= self._next_heartbeat:
            self._next_heartbeat = max(self._next_heartbeat + self.heartbeat_s, now)
            hb_stopped = self.faults.heartbeat_stop_s is not None and t >= self.faults.heartbeat_stop_s
            if not hb_stopped:
                out.append(proto.Heartbeat(self.state))
            out.append(self._monitor())
        status = self.plant.native.status_bits
        rising = status & ~self._last_status
        self._last_status = status
        for bit, code in (
            (proto.STATUS_OVERVOLTAGE, proto.EMCY_OVERVOLTAGE),
            (proto.STATUS_SATURATED, proto.EMCY_SATURATION),
            (proto.STATUS_WATCHDOG, proto.EMCY_WATCHDOG),
        ):
            if rising & bit:
                out.append(proto.Emcy(code, 0x05))
        if self.faults.emcy_at_s is not None and t >= self.faults.emcy_at_s and not self._emcy_sent:
            self._emcy_sent = True
            out.append(proto.Emcy(proto.EMCY_INJECTED, 0x81))
        return self._emit(out, now)

    def _monitor(self) -> proto.Monitor:
        n = self.plant.native
        return proto.Monitor(n.code(n.voltage_v), n.status_bits)

    def _in_dropout(self, now: float) -> bool:
        t = now - self.t0
        return any(a <= t < b for a, b in self.faults.dropout)

    def _emit(self, frames: list[proto.Frame], now: float) -> list[can.Message]:
        msgs = []
        for f in frames:
            if self.faults.drop_fraction and self._rng.random() < self.faults.drop_fraction:
                continue
            m = self.codec.encode(f)
            if (
                isinstance(f, proto.Displacement)
                and self.faults.corrupt_fraction
                and self._rng.random() < self.faults.corrupt_fraction
            ):
                m.data = m.data[:-2]
                m.dlc = len(m.data)
            m.timestamp = now
            msgs.append(m)
        return msgs


class VirtualPlant:
    """A ``PlantNode`` on python-can's in-process ``virtual`` bus.

    The node answers each frame on delivery: python-can's virtual bus delivers a frame by
    putting a copy into every other receiver's queue, and this node's place in the channel is
    taken by an object whose ``put`` hands the frame to the node and sends its answers back on
    the bus (to the other receivers' queues). So the plant's work runs in the sender's thread,
    inside its ``send``, and adds a few µs of Python to it, instead of a second Python thread
    taking turns with the sender for the GIL at every frame (at 10 kHz that cost the daemon a
    GIL hand-over of tens of µs each way). A low-rate thread polls the node for heartbeats,
    monitor frames and EMCY when no frames arrive. The bus never buffers for the node, so
    nothing it was sent is dropped or late.

    Use as a context manager; ``stop()`` joins the thread (bounded)."""

    def __init__(self, node: PlantNode, channel: str = "piezolin") -> None:
        self.node = node
        self.bus = VirtualBus(channel=channel, receive_own_messages=False)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._poll, name="piezolin-virtual-plant", daemon=True)
        self._poll_s = min(node.heartbeat_s / 10.0, 0.01)
        self._delivered = False
        # Take the bus's receive queue's place in the channel (see the class docstring); the
        # bus skips its own ``queue`` when sending, so the node never hears its own answers.
        members = self.bus.channel
        delivery = _Delivery(self._deliver)
        members[next(i for i, q in enumerate(members) if q is self.bus.queue)] = delivery
        self.bus.queue = delivery

    def __enter__(self) -> VirtualPlant:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def start(self) -> None:
        self._thread.start()

    def stop(self, timeout_s: float = 2.0) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout_s)
        self.bus.shutdown()

    def _deliver(self, msg: can.Message) -> None:
        with self._lock:
            self._delivered = True
            now = time.monotonic()
            out = self.node.handle(msg, now)
            out += self.node.poll(now)
            for m in out:
                self.bus.send(m)

    def _poll(self) -> None:
        # While frames arrive, each delivery polls the node; this thread then wakes only once
        # a heartbeat period, since every wake-up takes the GIL from the sender.
        wait = self._poll_s
        while not self._stop.wait(wait):
            with self._lock:
                busy, self._delivered = self._delivered, False
                if not busy:
                    for m in self.node.poll(time.monotonic()):
                        self.bus.send(m)
            wait = self.node.heartbeat_s if busy else self._poll_s


class _Delivery(queue.Queue[can.Message]):
    """A virtual-bus receiver that handles each frame as it is delivered (``VirtualPlant``)."""

    def __init__(self, handle: Any) -> None:
        super().__init__()
        self._handle = handle

    def put(self, msg: can.Message, block: bool = True, timeout: float | None = None) -> None:
        self._handle(msg)


LOOPBACK = "127.0.0.1"


class SocketcandServer:
    """A ``PlantNode`` behind the socketcand protocol on 127.0.0.1 (one client at a time).

    The handshake is the one python-can's client expects: ``< hi >``, then ``< ok >`` for
    ``< open CH >`` and for ``< rawmode >``, each in its own write; nothing else is sent until
    the client sends its first frame or 0.2 s have passed, so the last ``< ok >`` is read alone.
    """

    def __init__(self, make_node: Any, port: int = 0, channel: str = "can0") -> None:
        self.make_node = make_node
        self.channel = channel
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._sock.bind((LOOPBACK, port))
        self._sock.listen(1)
        self.port: int = self._sock.getsockname()[1]
        self._stop = threading.Event()
        self.node: PlantNode | None = None

    def stop(self) -> None:
        self._stop.set()

    def serve(self, max_seconds: float | None = None) -> None:
        """Serves clients until ``stop()`` or ``max_seconds``."""
        deadline = None if max_seconds is None else time.monotonic() + max_seconds
        self._sock.settimeout(0.05)
        try:
            while not self._stop.is_set() and (deadline is None or time.monotonic() < deadline):
                try:
                    conn, _ = self._sock.accept()
                except TimeoutError:
                    continue
                with conn:
                    self._session(conn, deadline)
        finally:
            self._sock.close()

    def _session(self, conn: socket.socket, deadline: float | None) -> None:
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        conn.settimeout(2.0)
        try:
            conn.sendall(b"< hi >")
            buf = self._expect(conn, b"< open ", b"")
            conn.sendall(b"< ok >")
            buf = self._expect(conn, b"< rawmode >", buf)
            conn.sendall(b"< ok >")
        except (OSError, ConnectionError) as e:
            log.warning("socketcand handshake failed: %s", e)
            return
        node = self.node = self.make_node()
        quiet_until = time.monotonic() + 0.2
        talking = False
        conn.setblocking(False)
        sel = selectors.DefaultSelector()
        sel.register(conn, selectors.EVENT_READ)
        text = buf.decode("ascii", "replace")
        try:
            while not self._stop.is_set() and (deadline is None or time.monotonic() < deadline):
                if sel.select(timeout=0.001):
                    try:
                        data = conn.recv(65536)
                    except BlockingIOError:
                        data = b"-"
                    if not data:
                        return
                    if data != b"-":
                        text += data.decode("ascii", "replace")
                now = time.monotonic()
                out: list[can.Message] = []
                while True:
                    start, end = text.find("<"), text.find(">")
                    if start < 0 or end < 0:
                        text = text[start:] if start >= 0 else ""
                        break
                    item, text = text[start : end + 1], text[end + 1 :]
                    msg = parse_send(item)
                    if msg is not None:
                        talking = True
                        # Each frame at its own time: frames that came in one TCP read must
                        # not arrive at the same instant, or the plant would hold the first
                        # setpoint for no time at all (and answer the next one with the
                        # voltage before it).
                        now = time.monotonic()
                        out += node.handle(msg, now)
                if talking or now >= quiet_until:
                    talking = True
                    out += node.poll(now)
                if out:
                    conn.sendall("".join(format_frame(m) for m in out).encode("ascii"))
        except (ConnectionError, OSError) as e:
            log.info("client gone: %s", e)
        finally:
            sel.close()

    @staticmethod
    def _expect(conn: socket.socket, token: bytes, buf: bytes) -> bytes:
        end_by = time.monotonic() + 5.0
        while True:
            i = buf.find(token)
            if i >= 0:
                j = buf.find(b">", i)
                if j >= 0:
                    return buf[j + 1 :]
            if time.monotonic() > end_by:
                raise ConnectionError(f"expected {token!r}, got {buf!r}")
            chunk = conn.recv(4096)
            if not chunk:
                raise ConnectionError("client closed during handshake")
            buf += chunk


def parse_send(item: str) -> can.Message | None:
    """``< send ID LEN B0 B1 … >`` (hex) as a message, or None for anything else."""
    parts = item.strip("<> ").split()
    if len(parts) < 3 or parts[0] != "send":
        return None
    try:
        can_id = int(parts[1], 16)
        n = int(parts[2], 16)
        data = bytes(int(b, 16) for b in parts[3 : 3 + n])
    except ValueError:
        return None
    if len(data) != n or n > 8:
        return None
    return can.Message(arbitration_id=can_id, data=data, is_extended_id=len(parts[1]) > 3)


def format_frame(msg: can.Message) -> str:
    """A message as socketcand's ``< frame ID SEC.USEC HEXBYTES >``."""
    ident = f"{msg.arbitration_id:08X}" if msg.is_extended_id else f"{msg.arbitration_id:03X}"
    ts = msg.timestamp or time.time()
    return f"< frame {ident} {ts:.6f} {bytes(msg.data).hex().upper()} >"
