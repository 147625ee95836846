"""The ``can`` driver backend: the shake table's CAN gateway, protocol from a DBC file.

- :mod:`drivers.can.protocol`: the DBC (``nsbc_table.dbc``), checked at start, turned
  into precomputed packers; CRC-8/SAE-J1850.
- :mod:`drivers.can.backend`: :class:`~drivers.can.backend.CanDriver`, hardware paced.
- :mod:`drivers.can.gateway`: the gateway side (the simulated table as a CAN node).
"""
