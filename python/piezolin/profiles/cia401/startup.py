"""The cia401 profile's start-up over NMT and SDO, with ``canopen``.

``start``: NMT pre-operational; with ``Settings.configure`` the SDO writes of ``configuration``
(RPDO/TPDO mapping of every axis's channel and transmission type 1, 0x6423 TRUE,
0x1006/0x1007/0x1019 SYNC, 0x1017 producer and 0x1016 consumer heartbeat, 0x1029, 0x6443/0x6444
fail-safe at 0 V on every output used); then a read-back check that the module will do what
the cycle needs, every output's fail-safe included (so a module left at its factory defaults
fails here with a clear message when ``configure`` is off); NMT start; wait for the operational
heartbeat. Every SDO abort or silence is one ``StartupError`` naming the object (``index:sub``)
and the abort code's meaning.
"""

from __future__ import annotations

import threading
import time

import can
import canopen
from canopen.objectdictionary import ObjectDictionary

from piezolin.cia301 import nmt, od, pdo, sdo
from piezolin.link import StartupError
from piezolin.profiles.cia401 import analog
from piezolin.profiles.cia401.settings import Settings


def configuration(link: Settings) -> list[tuple[int, int, int]]:
    """The SDO writes of a start-up with ``configure``, in order, as ``(index, sub, value)``.
    PDOs are disabled (COB-ID bit 31) while their mapping changes; 0x1019 is written while
    0x1006 is 0."""
    r, t = pdo.Pdo.rpdo(link.rpdo), pdo.Pdo.tpdo(link.tpdo)
    writes: list[tuple[int, int, int]] = []
    for p, cob, entries in ((r, link.rpdo_id, link.output_entries), (t, link.tpdo_id, link.input_entries)):
        writes += [
            (p.comm, 1, cob | pdo.COB_ID_DISABLED),
            (p.comm, 2, 1),
            (p.mapping, 0, 0),
            *((p.mapping, sub, entry.encode()) for sub, entry in enumerate(entries, start=1)),
            (p.mapping, 0, len(entries)),
            (p.comm, 1, cob),
        ]
    writes += [
        (analog.AI_INTERRUPT_ENABLE, 0, 1),
        (od.CYCLE_PERIOD, 0, 0),
        (od.SYNC_OVERFLOW, 0, link.sync_counter),
        (od.CYCLE_PERIOD, 0, link.period_us),
        (od.SYNC_WINDOW, 0, link.window_us),
        (od.PRODUCER_HEARTBEAT, 0, link.heartbeat_ms),
        (od.CONSUMER_HEARTBEAT, 1, nmt.consumer_entry(link.daemon_node_id, link.consumer_heartbeat_ms)),
        (od.ERROR_BEHAVIOUR, 1, link.error_behaviour),
    ]
    for ch in link.output_channels:  # every output used goes to 0 V on a communication error
        writes += [(analog.AO_ERROR_MODE, ch, 1), (analog.AO_ERROR_VALUE, ch, link.output.count(0.0))]
    return writes


def required_objects(link: Settings) -> list[tuple[int, int]]:
    """Objects the EDS must have for this link."""
    channels = {(e.index, e.sub) for e in link.output_entries + link.input_entries}
    return sorted({(i, s) for i, s, _ in configuration(link)} | channels)


def load_od(link: Settings) -> ObjectDictionary:
    """The module's dictionary from its EDS (``link.eds``), checked for every object the link
    uses; ``StartupError`` naming the missing one."""
    try:
        dictionary = od.load(link.eds, link.node_id)
        for index, sub in required_objects(link):
            od.variable(dictionary, index, sub)
    except od.OdError as e:
        raise StartupError(str(e)) from e
    return dictionary


class _Sdo:
    """SDO access naming the object in every error."""

    def __init__(self, node: canopen.RemoteNode) -> None:
        self.node = node

    def _describe(self, index: int, sub: int) -> str:
        try:
            what = od.variable(self.node.object_dictionary, index, sub).qualname
        except od.OdError:
            what = "not in the EDS"
        return f"{od.name(index, sub)} ({what}) of node 0x{self.node.id:02X}"

    def write(self, index: int, sub: int, value: int) -> None:
        try:
            var = od.variable(self.node.object_dictionary, index, sub)
            self.node.sdo.download(index, sub, var.encode_raw(value))
        except od.OdError as e:
            raise StartupError(f"cannot write {od.name(index, sub)}: {e}") from e
        except canopen.SdoAbortedError as e:
            raise StartupError(f"SDO write of {self._describe(index, sub)} = 0x{value:X} aborted: {sdo.meaning(e.code)}") from e
        except canopen.SdoCommunicationError as e:
            raise StartupError(f"SDO write of {self._describe(index, sub)}: no valid answer ({e}); is the node on the bus?") from e

    def read(self, index: int, sub: int) -> int:
        try:
            var = od.variable(self.node.object_dictionary, index, sub)
            value = var.decode_raw(self.node.sdo.upload(index, sub))
        except od.OdError as e:
            raise StartupError(f"cannot read {od.name(index, sub)}: {e}") from e
        except canopen.SdoAbortedError as e:
            raise StartupError(f"SDO read of {self._describe(index, sub)} aborted: {sdo.meaning(e.code)}") from e
        except canopen.SdoCommunicationError as e:
            raise StartupError(f"SDO read of {self._describe(index, sub)}: no valid answer ({e}); is the node on the bus?") from e
        return int(value) if isinstance(value, (int, bool)) else 0


def check_ready(access: _Sdo, link: Settings) -> None:
    """``StartupError`` listing every setting of the module the cycle depends on that is not
    as the link needs it (read back over SDO)."""
    wrong: list[str] = []

    def expect(index: int, sub: int, what: str, ok: bool, got: str, want: str) -> None:
        if not ok:
            wrong.append(f"{what} {od.name(index, sub)} is {got}, expected {want}")

    pdos = ((pdo.Pdo.rpdo(link.rpdo), link.rpdo_id, link.output_entries),
            (pdo.Pdo.tpdo(link.tpdo), link.tpdo_id, link.input_entries))
    for p, cob, entries in pdos:
        got = access.read(p.comm, 1)
        expect(p.comm, 1, f"{p.label} COB-ID", got == cob, f"0x{got:08X}", f"0x{cob:03X} (enabled)")
        tt = access.read(p.comm, 2)
        ok = pdo.is_synchronous(tt) if p.receive else tt == 1
        kind = "synchronous" if pdo.is_synchronous(tt) else "event-driven"
        expect(p.comm, 2, f"{p.label} transmission type", ok, f"{tt} ({kind})", "1 (synchronous, every SYNC)")
        n = access.read(p.mapping, 0)
        mapped = [pdo.Entry.decode(access.read(p.mapping, s)) for s in range(1, n + 1)]
        expect(p.mapping, 0, f"{p.label} mapping", mapped == entries, ", ".join(map(str, mapped)) or "empty",
               ", ".join(map(str, entries)))
    for ch in link.output_channels:  # every output used goes to 0 V by itself on a communication error
        mode, value = access.read(analog.AO_ERROR_MODE, ch), access.read(analog.AO_ERROR_VALUE, ch)
        expect(analog.AO_ERROR_MODE, ch, f"output {ch}'s error mode", mode == 1, str(mode), "1 (to the error value)")
        zero = link.output.count(0.0)
        expect(analog.AO_ERROR_VALUE, ch, f"output {ch}'s error value", value == zero, str(value), f"{zero} (0 V)")
    got = access.read(od.SYNC_OVERFLOW, 0)
    expect(od.SYNC_OVERFLOW, 0, "SYNC counter overflow", got == link.sync_counter, str(got), str(link.sync_counter))
    got = access.read(od.PRODUCER_HEARTBEAT, 0)
    expect(od.PRODUCER_HEARTBEAT, 0, "producer heartbeat time", got != 0, "0 (no heartbeat)", "a heartbeat period [ms]")
    if wrong:
        hint = "set configure = true or configure the module" if not link.configure else "the module did not keep its configuration"
        raise StartupError(f"node 0x{link.node_id:02X} is not set up for the synchronous cycle: " + "; ".join(wrong) + f" ({hint})")


def receive_failure(network: canopen.Network) -> BaseException | None:
    """The error that stopped ``network``'s notifier from receiving, if one did."""
    notifier = network.notifier
    return None if notifier is None else notifier.exception


def start(network: canopen.Network, link: Settings, dictionary: ObjectDictionary) -> list[tuple[int, int, int]]:
    """Brings the module up (see the module doc); the SDO writes made. ``network`` is
    connected (``Network(bus).connect()``)."""
    node = canopen.RemoteNode(link.node_id, dictionary)
    network.add_node(node)
    operational = threading.Event()

    def on_heartbeat(can_id: int, data: bytearray, timestamp: float) -> None:
        if len(data) == 1 and data[0] == nmt.OPERATIONAL:
            operational.set()

    access = _Sdo(node)
    try:
        network.send_message(nmt.COB_ID, nmt.command(nmt.ENTER_PRE_OPERATIONAL, link.node_id))
        writes = configuration(link) if link.configure else []
        for index, sub, value in writes:
            access.write(index, sub, value)
        check_ready(access, link)
        network.subscribe(nmt.HEARTBEAT_COB_ID + link.node_id, on_heartbeat)
        try:
            network.send_message(nmt.COB_ID, nmt.command(nmt.START, link.node_id))
            deadline = time.monotonic() + link.startup_timeout_s
            while not operational.wait(min(0.05, max(0.0, deadline - time.monotonic()))):
                if receive_failure(network) is not None or time.monotonic() >= deadline:
                    raise StartupError(
                        f"no operational heartbeat from node 0x{link.node_id:02X} within {link.startup_timeout_s:g} s after NMT start"
                    )
        finally:
            network.unsubscribe(nmt.HEARTBEAT_COB_ID + link.node_id, on_heartbeat)
    except Exception as e:
        failed = receive_failure(network)
        if failed is not None:  # the cause, whichever step noticed it (an SDO or the heartbeat unanswered, a send)
            raise StartupError(f"bus receive failed during start-up: {type(failed).__name__}: {failed}") from failed
        if isinstance(e, (can.CanError, OSError)):  # an interface may raise the socket's own error (socketcand)
            raise StartupError(f"bus send failed during start-up: {e}") from e
        raise
    finally:
        del network[link.node_id]
    return writes
