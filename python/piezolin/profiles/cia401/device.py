"""The simulated CiA 401 analog I/O module: the simulated plant's amplifier input on analog
output 1 (0x6411:1), its displacement sensor on analog input 1 (0x6401:1 / 0x6402:1). Around
several plants (one per axis, up to ``MAX_CHANNELS``), plant ``k``'s amplifier is on output
``k`` and its sensor on input ``k``; the SYNC samples every input at once and applies every
output at once. With a ``coupling`` matrix ``K`` the sensors see each other's axes, as on a
coupled XY stage: input ``i`` reads ``Σ_j K[i, j]·z_j`` (``piezolin.coupling``), ``z_j`` plant
``j``'s own reading.

Transport-free like the piezolin profile's ``PlantNode``: ``handle(msg, now)`` and ``poll(now)`` return
the frames to send (``now`` in monotonic seconds, any clock the caller chooses). What it does,
by CiA 301/401:

- NMT state machine: boot-up ``[0x00]`` on 0x700 + N at start and after a reset (pending for
  the next ``poll``), then PRE-OPERATIONAL; start, stop, pre-operational, reset node (every
  value back to the EDS default) and reset communication (0x1000–0x1FFF back).
- SDO server on 0x600/0x580 + N (``sdo.SdoServer``), except in STOPPED.
- Heartbeat producer (0x1017, also sent at once on a state change, as CANopenNode does) and
  consumer (0x1016). On a consumer expiry: EMCY 0x8130 (manufacturer byte 0 = the silent
  node), error register bit 4, 0x1029:1 (0 → pre-operational, 1 → no change, 2 → stopped),
  and each analog output whose 0x6443 is 1 goes to its 0x6444 value until a new output value
  arrives: the module drives 0 V by itself when the daemon dies.
- SYNC consumer (0x1005): a SYNC whose length does not match 0x1019 (one counter byte when it
  is 2..240, none when 0) raises EMCY 0x8240 (byte 0 = the length) and is ignored. At a SYNC
  in OPERATIONAL: inputs sampled (``sample_after_output`` False, the default), then the
  synchronous RPDO received since the previous SYNC applied, then synchronous TPDOs sent
  (type 1..240 every n-th SYNC, type 0 when the value changed). With ``sample_after_output``
  the inputs are sampled ``settle_s`` after the new output instead.
- RPDOs (OPERATIONAL only): a payload shorter than the mapping raises EMCY 0x8210, longer
  0x8220 (byte 0 = the length), and the frame is ignored; synchronous ones (type 0..240) are
  double-buffered to the next SYNC, event-driven ones applied at once.
- Event-driven TPDOs (254/255) only while 0x6423 is TRUE (CiA 401: analog inputs do not
  interrupt until enabled): sent when the value changes, no more often than the inhibit time
  (sub 3, 100 µs), and at the event timer (sub 5, ms) if set.
- PDO configuration rules: see ``pdo.check_write``.

The input after the plants' (input 2 around one plant: 0x6401:2, 0x6402:2) is wired to the
first amplifier's voltage monitor output: its output voltage / ``MONITOR_RATIO``, ±10 V =
±32767 (a lab wires it the same way to watch what the actuator gets).

The module drives its analog output continuously, so the plant's own setpoint watchdog never
fires behind it: the fail-safe is the module's.
"""

from __future__ import annotations

from collections import deque
from pathlib import Path
from typing import Any

import can

from piezolin.cia301 import emcy, nmt, od, pdo, sdo, sync
from piezolin.coupling import Coupling
from piezolin.profiles.cia401 import analog
from piezolin.profiles.cia401.settings import DEFAULT_NODE_ID, EDS_PATH
_INT16 = (-32768, 32767)
_SYNC_PRODUCER = 1 << 30  # 0x1005 bit 30: this node produces SYNC
_INT32 = (-(2**31), 2**31 - 1)
#: The amplifier's voltage monitor: output voltage / 10 on the input after the plants'.
MONITOR_RATIO = 10.0
#: The most plants (analog outputs with an amplifier, inputs with a sensor) the module drives.
MAX_CHANNELS = 4
_MONITOR_FULL_SCALE_V = 10.0


def monitor_volts(count: int) -> float:
    """The amplifier's output voltage [V] that analog input 2's 16-bit ``count`` stands for."""
    return count / 32767 * _MONITOR_FULL_SCALE_V * MONITOR_RATIO


def _clamp(v: int, lim: tuple[int, int]) -> int:
    return max(lim[0], min(lim[1], v))


class Cia401Device:
    """The module at node ``node_id`` around ``plant`` (a ``piezolin.sim.Plant`` or a
    ``piezolin._native.Plant``, or a list of 1 to ``MAX_CHANNELS`` of them: channel ``k``'s).

    ``output``: count ↔ volts of the analog outputs (the module's DAC). ``amp_input_full_scale_v``:
    the amplifier input voltage that the plant's DAC code 32767 stands for (the plant's
    ``dac_full_scale_v``; read from a ``sim.Plant``'s parameters when not given).
    ``input_um_per_count``: the sensor channel's scale at 16 bits (0x6401); 0x6402 carries the
    same range with 16 more bits. ``sample_after_output``/``settle_s``: see the module doc."""

    def __init__(
        self,
        plant: Any,
        node_id: int = DEFAULT_NODE_ID,
        now: float = 0.0,
        eds: str | Path | None = None,
        output: analog.Scaling | None = None,
        amp_input_full_scale_v: float | None = None,
        input_um_per_count: float = 0.005,
        sample_after_output: bool = False,
        settle_s: float = 50e-6,
        coupling: Any = None,
    ) -> None:
        if not 1 <= node_id <= 0x7F:
            raise ValueError(f"node id must be 1..127, got {node_id}")
        if not input_um_per_count > 0:
            raise ValueError(f"input_um_per_count must be > 0, got {input_um_per_count}")
        if not settle_s >= 0:
            raise ValueError(f"settle_s must be >= 0, got {settle_s}")
        plants = list(plant) if isinstance(plant, (list, tuple)) else [plant]
        if not 1 <= len(plants) <= MAX_CHANNELS:
            raise ValueError(f"the module drives 1 to {MAX_CHANNELS} plants (one per channel), got {len(plants)}")
        #: Each channel's plant (the Rust one), channel 1 first.
        self.natives = [p.native if hasattr(p, "native") else p for p in plants]
        self.native = self.natives[0]
        #: The sensors' coupling matrix (None: each input reads its own plant only).
        self.coupling = None if coupling is None else Coupling(coupling)
        if self.coupling is not None and self.coupling.axes != len(plants):
            raise ValueError(f"a coupling matrix of {self.coupling.axes} axes for {len(plants)} plants")
        if amp_input_full_scale_v is None:
            params = getattr(plants[0], "params", {})
            amp_input_full_scale_v = float(params.get("dac_full_scale_v", 10.0))
        if not amp_input_full_scale_v > 0:
            raise ValueError(f"amp_input_full_scale_v must be > 0, got {amp_input_full_scale_v}")
        self.node_id = node_id
        self.od = od.load(EDS_PATH if eds is None else eds, node_id)
        for ch in range(1, len(plants) + 1):
            for index in (analog.AO16, analog.AI16, analog.AO_ERROR_MODE, analog.AO_ERROR_VALUE):
                od.variable(self.od, index, ch)  # OdError naming what the EDS lacks
        self.values = od.Values(self.od)
        self._present = {(v.index, v.subindex) for v in od.entries(self.od)}
        self.output = output or analog.Scaling()
        self.amp_input_full_scale_v = amp_input_full_scale_v
        self.input_um_per_count = input_um_per_count
        self.sample_after_output = sample_after_output
        self.settle_s = settle_s
        self.sdo = sdo.SdoServer(self)
        self.consumer = nmt.HeartbeatConsumer()
        self.pdos = sorted({p for i in self.od.indices if (p := pdo.find(i)) is not None}, key=lambda p: p.comm)
        #: Every SDO download applied, as ``(index, sub)``, in order.
        self.downloads: list[tuple[int, int]] = []
        #: The last EMCY codes sent, oldest first.
        self.emcies: deque[int] = deque(maxlen=64)
        self.syncs = 0
        for n in self.natives:
            n.enable(True)
        self._t = now
        self._now = now
        self._boot(now)

    # -- NMT -------------------------------------------------------------------------------

    def _boot(self, now: float) -> None:
        self.state = nmt.PRE_OPERATIONAL
        self._pending = [self._frame(nmt.HEARTBEAT_COB_ID + self.node_id, nmt.heartbeat(nmt.BOOT_UP))]
        self._next_heartbeat = now + self._heartbeat_period_s()
        self.consumer.configure(self._consumer_entries())
        self._rpdo_buffer: dict[int, list[tuple[pdo.Entry, od.Value]]] = {}
        self._tpdo_last: dict[int, tuple[bytes, float]] = {}
        self._fail_safe = False
        self.syncs = 0

    def _set_state(self, state: int, out: list[can.Message]) -> None:
        if state == self.state:
            return
        self.state = state
        if state == nmt.OPERATIONAL:
            self.syncs = 0
            self._rpdo_buffer = {}
            self._tpdo_last = {}
        if self._heartbeat_period_s() != float("inf"):
            out.append(self._heartbeat())
            self._next_heartbeat = self._now + self._heartbeat_period_s()

    def _nmt(self, data: bytes, out: list[can.Message]) -> None:
        if len(data) != 2 or data[1] not in (0, self.node_id):
            return
        cmd = data[0]
        if cmd == nmt.START:
            self._set_state(nmt.OPERATIONAL, out)
        elif cmd == nmt.STOP:
            self._set_state(nmt.STOPPED, out)
        elif cmd == nmt.ENTER_PRE_OPERATIONAL:
            self._set_state(nmt.PRE_OPERATIONAL, out)
        elif cmd in (nmt.RESET_NODE, nmt.RESET_COMMUNICATION):
            self.values.reset(0x1000, 0x2000) if cmd == nmt.RESET_COMMUNICATION else self.values.reset(0, 0x10000)
            self._boot(self._now)

    def _heartbeat_period_s(self) -> float:
        ms = self.values.number(od.PRODUCER_HEARTBEAT)
        return ms / 1000.0 if ms else float("inf")

    def _heartbeat(self) -> can.Message:
        return self._frame(nmt.HEARTBEAT_COB_ID + self.node_id, nmt.heartbeat(self.state))

    def _consumer_entries(self) -> list[int]:
        n = self.values.number(od.CONSUMER_HEARTBEAT, 0)
        return [self.values.number(od.CONSUMER_HEARTBEAT, s) for s in range(1, n + 1)]

    @property
    def heartbeat_s(self) -> float:
        """How often ``poll`` needs calling when no frames arrive [s]."""
        times = [self._heartbeat_period_s()] + [(e & 0xFFFF) / 4000.0 for e in self._consumer_entries() if e & 0xFFFF]
        return min(min(times), 0.1)

    # -- frames ------------------------------------------------------------------------------

    def handle(self, msg: can.Message, now: float) -> list[can.Message]:
        """Frames to send in answer to ``msg`` received at ``now``."""
        self._advance(now)
        out: list[can.Message] = []
        if msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame:
            return out
        cob, data = msg.arbitration_id, bytes(msg.data)
        if cob == nmt.COB_ID:
            self._nmt(data, out)
        elif cob == self.values.number(od.COB_ID_SYNC) & 0x7FF:
            self._sync(data, out)
        elif cob == sdo.REQUEST_COB_ID + self.node_id:
            if self.state != nmt.STOPPED:
                response = self.sdo.handle(data)
                if response:
                    out.append(self._frame(sdo.RESPONSE_COB_ID + self.node_id, response))
        elif nmt.HEARTBEAT_COB_ID < cob <= nmt.HEARTBEAT_COB_ID + 0x7F and len(data) == 1:
            if self.consumer.heard(cob - nmt.HEARTBEAT_COB_ID, now):
                self._set_register(self._register() & ~emcy.REGISTER_COMMUNICATION)
                self._emcy(emcy.NO_ERROR, b"", out)
        elif self.state == nmt.OPERATIONAL:
            self._rpdo(cob, data, out)
        self._drive()
        return out

    def poll(self, now: float) -> list[can.Message]:
        """Frames due at ``now``: boot-up, heartbeats, consumer expiry, event-driven TPDOs."""
        self._advance(now)
        out, self._pending = self._pending, []
        if now >= self._next_heartbeat:
            out.append(self._heartbeat())
            self._next_heartbeat = max(self._next_heartbeat + self._heartbeat_period_s(), now)
        for node in self.consumer.expired(now):
            self._communication_error(node, out)
        if self.state == nmt.OPERATIONAL and self.values.number(analog.AI_INTERRUPT_ENABLE):
            self._event_tpdos(now, out)
        self._drive()
        return out

    def _frame(self, cob: int, data: bytes) -> can.Message:
        return can.Message(arbitration_id=cob, data=data, is_extended_id=False, timestamp=self._now)

    # -- EMCY and errors --------------------------------------------------------------------

    def _register(self) -> int:
        return self.values.number(od.ERROR_REGISTER)

    def _set_register(self, value: int) -> None:
        generic = emcy.REGISTER_GENERIC if value & ~emcy.REGISTER_GENERIC else 0
        self.values[(od.ERROR_REGISTER, 0)] = (value & ~emcy.REGISTER_GENERIC) | generic

    def _emcy(self, code: int, info: bytes, out: list[can.Message]) -> None:
        cob = self.values.number(od.COB_ID_EMCY)
        if self.state == nmt.STOPPED or cob & pdo.COB_ID_DISABLED:
            return
        self.emcies.append(code)
        out.append(self._frame(cob & 0x7FF, emcy.payload(code, self._register(), info)))

    def _communication_error(self, node: int, out: list[can.Message]) -> None:
        self._set_register(self._register() | emcy.REGISTER_COMMUNICATION)
        self._emcy(emcy.HEARTBEAT, bytes([node]), out)
        self._fail_safe = True
        behaviour = self.values.number(od.ERROR_BEHAVIOUR, 1) if (od.ERROR_BEHAVIOUR, 1) in self._present else 0
        if behaviour == od.ERROR_TO_PRE_OPERATIONAL and self.state == nmt.OPERATIONAL:
            self._set_state(nmt.PRE_OPERATIONAL, out)
        elif behaviour == od.ERROR_TO_STOPPED:
            self._set_state(nmt.STOPPED, out)

    # -- plant I/O --------------------------------------------------------------------------

    def _advance(self, now: float) -> None:
        self._now = now
        if now > self._t:
            for n in self.natives:
                n.advance(now - self._t)
            self._t = now

    def describe(self) -> str:
        """Where the module was left: its NMT state, its output and the SYNCs it saw."""
        counts = ", ".join(str(self.output_count(ch)) for ch in range(1, len(self.natives) + 1))
        return f"NMT state 0x{self.state:02X}, output count {counts}, {self.syncs} SYNCs"

    def output_count(self, channel: int = 1) -> int:
        """What analog output ``channel`` drives: 0x6411, or 0x6444 in the fail-safe."""
        if self._fail_safe and self.values.number(analog.AO_ERROR_MODE, channel) == 1:
            return _clamp(self.values.number(analog.AO_ERROR_VALUE, channel), _INT16)
        return self.values.number(analog.AO16, channel)

    def output_v(self, channel: int = 1) -> float:
        return self.output.volts(self.output_count(channel))

    def _drive(self) -> None:
        for ch, n in enumerate(self.natives, start=1):
            code = round(self.output_v(ch) / self.amp_input_full_scale_v * 32767)
            n.set_code(_clamp(code, (-32767, 32767)))

    def _sample(self) -> None:
        z_um = [n.advance(0.0) for n in self.natives]
        sensed = z_um if self.coupling is None else self.coupling.matrix @ z_um
        for ch, y_um in enumerate(sensed, start=1):
            self.values[(analog.AI16, ch)] = _clamp(round(y_um / self.input_um_per_count), _INT16)
            if (analog.AI32, ch) in self._present:
                self.values[(analog.AI32, ch)] = _clamp(round(y_um / self.input_um_per_count * 65536), _INT32)
        monitor = self.native.voltage_v / MONITOR_RATIO / _MONITOR_FULL_SCALE_V
        ch = len(self.natives) + 1
        if (analog.AI16, ch) in self._present:
            self.values[(analog.AI16, ch)] = _clamp(round(monitor * 32767), _INT16)
        if (analog.AI32, ch) in self._present:
            self.values[(analog.AI32, ch)] = _clamp(round(monitor * 32767 * 65536), _INT32)

    # -- SYNC and PDOs ----------------------------------------------------------------------

    def _sync(self, data: bytes, out: list[can.Message]) -> None:
        if self.state == nmt.STOPPED:
            return
        if len(data) != (1 if self.values.number(od.SYNC_OVERFLOW) else 0):
            self._emcy(emcy.SYNC_LENGTH, bytes([len(data)]), out)
            return
        if self.state != nmt.OPERATIONAL:
            return
        self.syncs += 1
        if not self.sample_after_output:
            self._sample()
        for number, values in self._rpdo_buffer.items():
            self._apply(values)
        self._rpdo_buffer = {}
        self._drive()
        if self.sample_after_output:
            for n in self.natives:
                n.advance(self.settle_s)
            self._t += self.settle_s
            self._sample()
        for p in self.pdos:
            if p.receive or not self._enabled(p):
                continue
            tt = self.values.number(p.comm, 2)
            if not pdo.is_synchronous(tt):
                continue
            data_out = pdo.pack(self.values, pdo.entries(self.values, p))
            last = self._tpdo_last.get(p.number)
            due = (last is None or last[0] != data_out) if tt == pdo.SYNC_ACYCLIC else self.syncs % tt == 0
            if due:
                self._send_tpdo(p, data_out, out)

    def _enabled(self, p: pdo.Pdo) -> bool:
        return not self.values.number(p.comm, 1) & pdo.COB_ID_DISABLED

    def _send_tpdo(self, p: pdo.Pdo, data: bytes, out: list[can.Message]) -> None:
        self._tpdo_last[p.number] = (data, self._now)
        out.append(self._frame(self.values.number(p.comm, 1) & 0x7FF, data))

    def _rpdo(self, cob: int, data: bytes, out: list[can.Message]) -> None:
        for p in self.pdos:
            if not (p.receive and self._enabled(p) and self.values.number(p.comm, 1) & 0x7FF == cob):
                continue
            mapped = pdo.entries(self.values, p)
            n = pdo.length_bytes(mapped)
            if len(data) != n:
                code = emcy.PDO_TOO_SHORT if len(data) < n else emcy.PDO_TOO_LONG
                self._emcy(code, bytes([len(data)]), out)
                return
            values = pdo.unpack(self.values, mapped, data)
            if pdo.is_synchronous(self.values.number(p.comm, 2)):
                self._rpdo_buffer[p.number] = values
            else:
                self._apply(values)
            return

    def _apply(self, values: list[tuple[pdo.Entry, od.Value]]) -> None:
        for e, v in values:
            self.values[(e.index, e.sub)] = v
            if e.index == analog.AO16:
                self._fail_safe = False

    def _event_tpdos(self, now: float, out: list[can.Message]) -> None:
        event = [p for p in self.pdos if not p.receive and self._enabled(p) and not pdo.is_synchronous(self.values.number(p.comm, 2))]
        if event:
            self._sample()
        for p in event:
            data = pdo.pack(self.values, pdo.entries(self.values, p))
            last = self._tpdo_last.get(p.number)
            inhibit_s = self._sub(p.comm, 3) * 100e-6
            timer_s = self._sub(p.comm, 5) / 1000.0
            if last is None:
                due = True
            elif now - last[1] < inhibit_s:
                due = False
            else:
                due = last[0] != data or (timer_s > 0 and now - last[1] >= timer_s)
            if due:
                self._send_tpdo(p, data, out)

    def _sub(self, index: int, sub: int) -> int:
        return self.values.number(index, sub) if (index, sub) in self._present else 0

    # -- the SDO server's dictionary ----------------------------------------------------------

    def upload(self, index: int, sub: int) -> bytes:
        if index in (analog.AI16, analog.AI32) and sub >= 1:
            self._sample()
        return self.values.upload(index, sub)

    def check_download(self, index: int, sub: int) -> None:
        if not self.values.entry(index, sub).writable:
            raise sdo.SdoAbort(sdo.ABORT_READ_ONLY)

    def download(self, index: int, sub: int, data: bytes) -> None:
        value = self.values.decode_download(index, sub, data)
        if isinstance(value, int):
            self._check(index, sub, value)
        self.values[(index, sub)] = value
        self.downloads.append((index, sub))
        if index == od.CONSUMER_HEARTBEAT:
            self.consumer.configure(self._consumer_entries())
        elif index == od.PRODUCER_HEARTBEAT:
            self._next_heartbeat = self._now + self._heartbeat_period_s()
        elif index == analog.AO16:
            self._fail_safe = False

    def _check(self, index: int, sub: int, value: int) -> None:
        """Object-specific rules of a download; ``SdoAbort`` when ``value`` breaks one."""
        pdo.check_write(self.values, index, sub, value, self.state == nmt.PRE_OPERATIONAL)
        if index == od.SYNC_OVERFLOW:
            if self.values.number(od.CYCLE_PERIOD) != 0:
                raise sdo.SdoAbort(sdo.ABORT_DEVICE_STATE)
            try:
                sync.check_overflow(value)
            except sync.SyncError:
                raise sdo.SdoAbort(sdo.ABORT_VALUE) from None
        elif index == od.COB_ID_SYNC and value & (pdo.COB_ID_EXTENDED | _SYNC_PRODUCER):
            raise sdo.SdoAbort(sdo.ABORT_VALUE)  # 29-bit ids, and producing SYNC, unsupported
        elif index == od.COB_ID_EMCY and value & pdo.COB_ID_EXTENDED:
            raise sdo.SdoAbort(sdo.ABORT_VALUE)
        elif index == od.ERROR_BEHAVIOUR and sub >= 1 and value > od.ERROR_TO_STOPPED:
            raise sdo.SdoAbort(sdo.ABORT_VALUE)
        elif index == analog.AO_ERROR_MODE and value > 1:
            raise sdo.SdoAbort(sdo.ABORT_VALUE)
        elif index == od.CONSUMER_HEARTBEAT and sub >= 1 and value & 0xFFFF and value >> 16 & 0x7F:
            for s, e in enumerate(self._consumer_entries(), start=1):
                if s != sub and e & 0xFFFF and e >> 16 & 0x7F == value >> 16 & 0x7F:
                    raise sdo.SdoAbort(sdo.ABORT_INCOMPATIBLE)
