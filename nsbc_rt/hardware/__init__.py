"""The hardware interface: what the real-time loop knows of a shake table.

- :mod:`nsbc_rt.hardware.driver`: the :class:`~nsbc_rt.hardware.driver.Driver` ABC
  (lifecycle and per-sample ``read``/``write``), the measurement layout and the
  compiled-I/O hook;
- :mod:`nsbc_rt.hardware.registry`: backends found by name (run-time registrations,
  the ``nsbc_rt.drivers`` entry points, the builtin ``sim`` and ``can``), each
  validating its own ``[driver.<name>]`` table.

Backends (``nsbc_rt.drivers.*``, the repository's ``drivers/`` folder) depend on this
package; nothing in it imports a backend except by name, when it is opened.
"""
