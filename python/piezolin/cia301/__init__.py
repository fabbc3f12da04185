"""CANopen CiA 301 basics, written once and used by every link profile (docs/design.md §4).

Laid out like the ``canopen`` library, one module per service:

- ``bits``: frame bits with bit stuffing and the bus budget (``check_load``).
- ``nmt``: NMT commands and states, boot-up and heartbeat frames, the heartbeat consumer.
- ``emcy``: emergency codes, frames and their decoding (``Emergency``).
- ``sync``: SYNC frames with and without the counter byte.
- ``sdo``: abort codes and their meanings, a transport-free SDO server.
- ``od``: the communication objects, loading an EDS with ``canopen``, a device's values.
- ``pdo``: mapping entries, the PDO configuration rules, packing RPDO/TPDO payloads.
"""
