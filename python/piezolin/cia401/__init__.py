"""CANopen CiA 301 / CiA 401 profile: a standard analog I/O module on the bus (docs/design.md §8).

Laid out like the ``canopen`` library, one module per service, device and master sides apart:

- ``od``: object indices, the shipped EDS, loading an EDS with ``canopen``, the device's values.
- ``sdo``: abort codes and their meanings, a transport-free SDO server.
- ``nmt``: NMT commands and states, boot-up and heartbeat frames, the heartbeat consumer.
- ``sync``: SYNC frames with and without the counter byte.
- ``pdo``: mapping entries, PDO configuration rules, packing RPDO/TPDO payloads.
- ``emcy``: emergency codes and frames.
- ``analog``: the count ↔ volt scaling of analog values (left/right justified).
- ``device``: the simulated CiA 401 module around the simulated plant (transport-free).
- ``master``: the daemon's side: start-up over SDO/NMT with ``canopen``, the cycle codec and
  the bus budget.
"""
