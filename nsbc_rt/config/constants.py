"""Physical constants shared by the config, the records and the identification."""

from __future__ import annotations

#: standard gravity [m/s^2]
GRAVITY_MPS2 = 9.80665
