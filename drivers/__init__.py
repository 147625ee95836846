"""Shake-table driver backends, installed as ``nsbc_rt.drivers``.

Each backend depends on the core (:mod:`nsbc_rt.hardware` for the driver ABC and the
registry, :mod:`nsbc_rt.config`, :mod:`nsbc_rt.errors`); the core finds them only by
name, through :func:`nsbc_rt.hardware.registry.open_driver`.
"""
