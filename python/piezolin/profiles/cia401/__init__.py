"""The cia401 profile: a standard CANopen CiA 301/401 analog I/O module between the daemon and
the amplifier (docs/design.md §8). The module's analog output feeds the amplifier's input, its
analog input reads the displacement sensor; the daemon sets it up over SDO and drives it with
SYNC and synchronous PDOs.

- ``settings``: the ``[device]`` keys (``Settings``), the shipped EDS.
- ``analog``: the CiA 401 analog objects and the count ↔ volt scaling.
- ``startup``: NMT and the SDO configuration with ``canopen``, the read-back check.
- ``cycle``: the RPDO + SYNC per tick, readings placed by SYNC count, the cycle's bits.
- ``link``: the daemon's link (``Cia401Link``).
- ``device``: the simulated module around the simulated plant (``Cia401Device``).
"""

from __future__ import annotations

from typing import Any

import can
from canopen.objectdictionary import ObjectDictionary

from piezolin import checks
from piezolin.link import StartupError
from piezolin.profiles import COUPLING_OPTION, Context, PlantOption, Profile, ProfileError
from piezolin.profiles.cia401 import cycle, startup
from piezolin.profiles.cia401.device import Cia401Device
from piezolin.profiles.cia401.link import Cia401Link
from piezolin.profiles.cia401.settings import DEFAULT_NODE_ID, MAX_CHANNELS, Settings
from piezolin.sim.plant import Plant


def _axis_channels(context: Context) -> tuple[tuple[int, int], ...]:
    """Each ``[[axis]]`` table's (output, input) channels, an axis without them taking its
    number's; ``ProfileError`` naming the axis whose channel is not one of the module's or is
    another axis's."""
    channels = tuple((ax.output or k, ax.input or k) for k, ax in enumerate(context.axes, start=1))
    for which, key in enumerate(("output", "input")):
        seen: dict[int, str] = {}
        for ax, pair in zip(context.axes, channels):
            ch = pair[which]
            given = "" if getattr(ax, key) is not None else " (its number: not given)"
            if not 1 <= ch <= 0xFE:
                raise ProfileError(f"[[axis]] {ax.name!r}: {key} = {ch}: must be a channel 1..254 of the module")
            if ch in seen:
                raise ProfileError(f"[[axis]] {ax.name!r}: {key} = {ch}{given} is also [[axis]] {seen[ch]!r}'s")
            seen[ch] = ax.name
    return channels


class Cia401Profile(Profile):
    name = "cia401"
    description = "a standard CiA 401 analog I/O module (SDO set-up, SYNC-driven PDOs)"
    default_node_id = DEFAULT_NODE_ID
    # The module shares the bus with its SDO answers, heartbeats, EMCYs and other nodes.
    max_bus_load = 0.40
    tick_frames = "SYNC + setpoint RPDO + reading TPDO"
    node_outlives_session = True
    max_axes = MAX_CHANNELS
    device_keys = {
        "daemon_node_id": checks.NODE_ID,
        "eds": checks.STR,
        "configure": checks.BOOL,
        "output": checks.TABLE,
        "input": checks.TABLE,
        "sync_counter": checks.INT,
        "sync_window_us": checks.INT,
        "heartbeat_ms": checks.INT,
        "consumer_heartbeat_ms": checks.INT,
        "sample_after_output": checks.BOOL,
        "measure_sampling": checks.BOOL,
        "measure_step_v": checks.num(-1000, 1000),
        "error_behaviour": checks.INT,
        "rpdo": checks.INT,
        "rpdo_cob_id": checks.INT,
        "tpdo": checks.INT,
        "tpdo_cob_id": checks.INT,
    }
    plant_options = (
        PlantOption("--eds", {"default": None, "help": "the EDS the module serves (default: the shipped one)"}),
        PlantOption("--input-um-per-count", {"type": float, "default": None, "help": (
            "the sensor's scale on analog input 1 at 16 bits, µm per count (default 0.005: ±163.8 µm)")}),
        PlantOption("--sample-after-output", {"action": "store_true", "default": None, "help": (
            "sample the inputs after applying the new output at a SYNC (default: before)")}),
        COUPLING_OPTION,
    )

    def settings(self, device: dict[str, Any], context: Context) -> Settings:
        d, a = context.daemon, context.amplifier
        table = {k: v for k, v in device.items() if k not in ("profile", "daemon_node_id")}
        if "eds" in table:
            table["eds"] = context.base / table["eds"]
        own = device.get("daemon_node_id", Settings.daemon_node_id)
        channels = _axis_channels(context)
        try:
            link = Settings.from_table({**table, "startup_timeout_s": d["startup_timeout_s"]}, d["rate_hz"], own,
                                       channels)
        except (ValueError, TypeError) as e:
            raise ProfileError(str(e) if str(e).startswith("[device]") else f"[device] {e}") from e
        if d["heartbeat_timeout_s"] * 1000.0 <= link.heartbeat_ms:
            raise ProfileError(
                f"[daemon] heartbeat_timeout_s = {d['heartbeat_timeout_s']:g}: must be longer than the module's "
                f"heartbeat period, [device] heartbeat_ms = {link.heartbeat_ms}"
            )
        for where, amp in [(f"[[axis]] {ax.name!r}: [axis.amplifier]", ax.amplifier) for ax in context.axes] or \
                [("[amplifier]", a)]:
            span_v = max(abs(amp["u_min_v"]), abs(amp["u_max_v"])) / amp["gain"]
            if span_v > link.output.full_scale_v:
                raise ProfileError(
                    f"{where} u_min_v/u_max_v: ±{span_v * amp['gain']:g} V needs ±{span_v:g} V at the amplifier's "
                    f"input (gain {amp['gain']:g}), beyond the module's [device] output full_scale_v = "
                    f"{link.output.full_scale_v:g}"
                )
        return link

    def bits_per_tick(self, settings: Settings) -> int:
        return cycle.cycle_bits(settings)

    def prepare(self, settings: Settings) -> ObjectDictionary:
        """The module's EDS, loaded and checked for every object the link uses."""
        try:
            return startup.load_od(settings)
        except StartupError as e:
            raise StartupError(f"[device] eds: {e}") from e

    def open_link(self, settings: Settings, prepared: ObjectDictionary, bus: can.BusABC,
                  logger: can.Listener | None, amp_gain: float) -> Cia401Link:
        return Cia401Link(bus, settings, prepared, amp_gain, logger)

    def make_node(self, plant: Plant | list[Plant], node_id: int, now: float, **options: Any) -> Cia401Device:
        return Cia401Device(plant, node_id=node_id, now=now, **options)

    def demo_device(self, rate_hz: float) -> str:
        # The simulated sensor's range on the module's 16-bit input: ±163.8 µm. The synchronous
        # window is most of the period: over socketcand on a loaded host the module's answers can
        # leave later than half a period after their SYNC (they are still placed exactly; a later
        # one would be counted late and not used).
        return (f'[device]\nprofile = "{self.name}"\nnode_id = 0x{self.default_node_id:02X}\n'
                f"input = {{ um_per_count = 0.005 }}\nsync_window_us = {round(0.9e6 / rate_hz)}\n")


PROFILE = Cia401Profile()
