"""The ``sim`` backend: the nonlinear plant (:mod:`.plant`) behind the Driver API.

- :mod:`nsbc_rt.drivers.sim.settings`: its settings, ``[plant]`` (light: the config
  loader imports it);
- :mod:`nsbc_rt.drivers.sim.backend`: :class:`~nsbc_rt.drivers.sim.backend.SimPlantDriver`;
- :mod:`nsbc_rt.drivers.sim.can_node`: ``nsbc-rt plant``, the simulated table as a node
  on a CAN bus, behind the ``can`` backend's gateway protocol.
"""
