"""The cia401 profile's settings: the ``[device]`` table of a CiA 401 analog I/O module, every
value checked with an error naming its key."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from piezolin.cia301 import od, pdo, sync
from piezolin.profiles.cia401 import analog

#: The EDS of the simulated module, shipped with piezolin: the default ``[device] eds``.
EDS_PATH = Path(__file__).with_name("piezolin-cia401.eds")
#: The module's node id unless ``[device] node_id``.
DEFAULT_NODE_ID = 0x20


#: The most axes one module's PDOs carry: four int16 setpoints in RPDO2's 8 bytes.
MAX_CHANNELS = 4
#: The bytes one PDO carries.
PDO_BYTES = 8


@dataclass(frozen=True)
class Settings:
    """The CiA 401 link's settings (the ``[device]`` table), CiA 401 defaults: RPDO2
    (0x300 + N) → 0x6411:1, TPDO2 (0x280 + N) → 0x6401:1, ±10 V = ±32767 left-justified.
    Several axes: RPDO2 maps 0x6411 at each axis's output channel and TPDO2 0x6401 (or 0x6402)
    at each one's input channel, in the axes' order. Every value is checked here; errors name
    the key."""

    node_id: int = DEFAULT_NODE_ID
    #: The daemon's own node id: the module watches its heartbeat (0x1016).
    daemon_node_id: int = 0x01
    rate_hz: float = 1000.0
    configure: bool = True
    rpdo: int = 2
    rpdo_cob_id: int | None = None
    tpdo: int = 2
    tpdo_cob_id: int | None = None
    #: Each axis's analog output channel (0x6411 sub-index), in the axes' order.
    output_channels: tuple[int, ...] = (1,)
    output: analog.Scaling = field(default_factory=analog.Scaling)
    #: Each axis's analog input channel (0x6401/0x6402 sub-index), in the axes' order.
    input_channels: tuple[int, ...] = (1,)
    #: 16 → 0x6401 (INTEGER16), 32 → 0x6402 (INTEGER32).
    input_bits: int = 16
    #: The sensor channel's scale [µm per count]; the default is the simulated module's
    #: (±163.8 µm on ±32767).
    um_per_count: float = 0.005
    offset_um: float = 0.0
    #: 0x1019: 0 = SYNC without counter, else 2..240.
    sync_counter: int = 240
    #: 0x1007 [µs]; None: half the cycle period.
    sync_window_us: int | None = None
    heartbeat_ms: int = 100
    consumer_heartbeat_ms: int = 300
    #: 0x1029:1 on a communication error: 0 pre-operational, 1 no change, 2 stopped.
    error_behaviour: int = od.ERROR_TO_PRE_OPERATIONAL
    #: Whether the module samples its inputs after applying the new output at a SYNC.
    sample_after_output: bool = False
    #: Measure ``sample_after_output`` at start instead (``measure_sampling``): a step of
    #: ``measure_step_v`` [V at the module's output] and back, before the first tick.
    measure_sampling: bool = False
    measure_step_v: float = 1.0
    startup_timeout_s: float = 2.0
    #: The module's EDS (the daemon loads it with ``canopen`` and checks every object it uses).
    eds: Path = EDS_PATH

    def __post_init__(self) -> None:
        for name in ("node_id", "daemon_node_id"):
            v = getattr(self, name)
            if not 1 <= v <= 0x7F:
                raise ValueError(f"{name} must be 1..127, got {v}")
        if self.node_id == self.daemon_node_id:
            raise ValueError(f"node_id and daemon_node_id must differ, both are 0x{self.node_id:02X}")
        if not (math.isfinite(self.rate_hz) and self.rate_hz > 0):
            raise ValueError(f"rate_hz must be > 0, got {self.rate_hz}")
        for name in ("rpdo", "tpdo"):
            if not 1 <= getattr(self, name) <= 512:
                raise ValueError(f"{name} (the PDO number) must be 1..512, got {getattr(self, name)}")
        for name in ("rpdo_cob_id", "tpdo_cob_id"):
            v = getattr(self, name)
            if v is not None and not 0x001 <= v <= 0x7FF:
                raise ValueError(f"{name} must be an 11-bit id 0x001..0x7FF, got 0x{v:X}")
        for name in ("output_channels", "input_channels"):
            channels = getattr(self, name)
            if not 1 <= len(channels) <= MAX_CHANNELS:
                raise ValueError(f"{name} must name 1 to {MAX_CHANNELS} channels, got {channels}")
            for v in channels:
                if not 1 <= v <= 0xFE:
                    raise ValueError(f"{name.removesuffix('s')} must be 1..254, got {v}")
            if len(set(channels)) != len(channels):
                raise ValueError(f"{name} {channels}: a channel serves one axis only")
        if len(self.output_channels) != len(self.input_channels):
            raise ValueError(f"{len(self.output_channels)} output channels for {len(self.input_channels)} input "
                             "channels: one of each per axis")
        if self.input_bits not in (16, 32):
            raise ValueError(f"input_bits must be 16 (0x6401) or 32 (0x6402), got {self.input_bits}")
        if self.axes * self.input_bits // 8 > PDO_BYTES:
            raise ValueError(f"input_bits = {self.input_bits}: {self.axes} inputs of {self.input_bits} bits do not "
                             f"fit TPDO{self.tpdo}'s {PDO_BYTES} bytes; use 16-bit inputs (0x6401)")
        if not (math.isfinite(self.um_per_count) and self.um_per_count != 0):
            raise ValueError(f"um_per_count must be finite and non-zero, got {self.um_per_count}")
        sync.check_overflow(self.sync_counter)
        if self.sync_window_us is not None and not 0 < self.sync_window_us <= self.period_us:
            raise ValueError(f"sync_window_us must be 1..{self.period_us} (the period), got {self.sync_window_us}")
        for name in ("heartbeat_ms", "consumer_heartbeat_ms"):
            v = getattr(self, name)
            if not 1 <= v <= 0xFFFF:
                raise ValueError(f"{name} must be 1..65535 ms, got {v}")
        if self.error_behaviour not in (0, 1, 2):
            raise ValueError(f"error_behaviour must be 0, 1 or 2, got {self.error_behaviour}")
        if not (math.isfinite(self.measure_step_v) and 0 < abs(self.measure_step_v) <= self.output.full_scale_v):
            raise ValueError(
                f"measure_step_v must be non-zero and within ±{self.output.full_scale_v:g} V, got {self.measure_step_v}"
            )
        if not self.startup_timeout_s > 0:
            raise ValueError(f"startup_timeout_s must be > 0, got {self.startup_timeout_s}")

    @classmethod
    def from_table(cls, table: dict[str, Any], rate_hz: float, daemon_node_id: int,
                   channels: tuple[tuple[int, int], ...] = ()) -> Settings:
        """From a ``[device]`` table (``profile`` is the caller's; ``eds`` a path as given)::

            node_id = 0x20, configure = true, sync_counter = 240, heartbeat_ms = 100, …
            rpdo = 2, rpdo_cob_id = 0x320, tpdo = 2, tpdo_cob_id = 0x2A0      # optional
            output = { channel = 1, full_scale_v = 10.0, full_scale_count = 32767, bits = 16, left_justified = true }
            input  = { channel = 1, bits = 16, um_per_count = 0.005, offset_um = 0.0 }

        ``channels``: each ``[[axis]]`` table's (output, input) channels, which then replace
        ``output`` and ``input``'s ``channel``. ``ValueError`` naming an unknown key or a bad value."""
        t = dict(table)
        t.pop("profile", None)
        if "eds" in t:
            t["eds"] = Path(t["eds"])
        out, inp = dict(t.pop("output", {})), dict(t.pop("input", {}))
        for name, sub, allowed in (
            ("output", out, _OUTPUT_KEYS),
            ("input", inp, _INPUT_KEYS),
            ("", t, _LINK_KEYS),
        ):
            unknown = set(sub) - allowed
            if unknown:
                where = f"[device] {name}" if name else "[device]"
                raise ValueError(f"{where}: unknown key(s) {', '.join(sorted(unknown))}")
        kw: dict[str, Any] = dict(t, rate_hz=rate_hz, daemon_node_id=daemon_node_id)
        if channels:
            for name, sub in (("output", out), ("input", inp)):
                if "channel" in sub:
                    raise ValueError(f"[device] {name} channel = {sub['channel']}: with [[axis]] tables each axis "
                                     f"gives its own ({name} = N in the [[axis]] table)")
            kw["output_channels"] = tuple(o for o, _ in channels)
            kw["input_channels"] = tuple(i for _, i in channels)
        if "channel" in out:
            kw["output_channels"] = (out.pop("channel"),)
        kw["output"] = analog.Scaling(**out)
        if "channel" in inp:
            kw["input_channels"] = (inp.pop("channel"),)
        names = {"bits": "input_bits", "um_per_count": "um_per_count", "offset_um": "offset_um"}
        kw.update({names[key]: value for key, value in inp.items()})
        return cls(**kw)

    @property
    def axes(self) -> int:
        """How many axes the link drives (one output and one input channel each)."""
        return len(self.output_channels)

    @property
    def period_us(self) -> int:
        return round(1e6 / self.rate_hz)

    @property
    def window_us(self) -> int:
        return self.sync_window_us if self.sync_window_us is not None else self.period_us // 2

    @property
    def rpdo_id(self) -> int:
        return self.rpdo_cob_id if self.rpdo_cob_id is not None else pdo.Pdo.rpdo(self.rpdo).default_cob_id(self.node_id)

    @property
    def tpdo_id(self) -> int:
        return self.tpdo_cob_id if self.tpdo_cob_id is not None else pdo.Pdo.tpdo(self.tpdo).default_cob_id(self.node_id)

    @property
    def output_entries(self) -> list[pdo.Entry]:
        """RPDO's mapping: each axis's output, in the axes' order."""
        return [pdo.Entry(analog.AO16, ch, 16) for ch in self.output_channels]

    @property
    def input_entries(self) -> list[pdo.Entry]:
        """TPDO's mapping: each axis's input, in the axes' order."""
        index = analog.AI16 if self.input_bits == 16 else analog.AI32
        return [pdo.Entry(index, ch, self.input_bits) for ch in self.input_channels]


_OUTPUT_KEYS = {"channel", "full_scale_v", "full_scale_count", "bits", "left_justified"}
_INPUT_KEYS = {"channel", "bits", "um_per_count", "offset_um"}
_LINK_KEYS = {
    "node_id", "configure", "rpdo", "rpdo_cob_id", "tpdo", "tpdo_cob_id", "sync_counter", "sync_window_us",
    "heartbeat_ms", "consumer_heartbeat_ms", "error_behaviour", "sample_after_output", "measure_sampling",
    "measure_step_v", "startup_timeout_s", "eds",
}


