"""The ``can`` driver backend: the shake table's CAN gateway, protocol from a DBC file.

- :mod:`nsbc_rt.drivers.can.settings`: its settings, ``[driver.can]`` (light: no
  python-can; the config loader imports it);
- :mod:`nsbc_rt.drivers.can.protocol`: the DBC (``nsbc_table.dbc``), checked at start, turned
  into precomputed packers; CRC-8/SAE-J1850;
- :mod:`nsbc_rt.drivers.can.backend`: :class:`~nsbc_rt.drivers.can.backend.CanDriver`,
  hardware paced, its lifecycle the gateway's amplifier enable;
- :mod:`nsbc_rt.drivers.can.gateway`: the gateway side (the simulated table as a CAN node).
"""
