"""Supplementary brake velocity control (paper eq. brake_control).

    tau_brk = k_brk (V - V_eq)  for V > V_eq, else 0, saturated at 2000 Nm (front axle)

It acts outside the NMI: the drift controller sees the braking force as a
disturbance and rejects it. The paper writes the law with a minus sign for a
brake torque counted negative; driftgate commands positive brake torque.
"""

from __future__ import annotations

import msgspec
from numba import njit

from .pyops import pmin

BRAKE_SATURATION_NM = 2000.0


class BrakeGains(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    k_brk: float = 1500.0  # [Nm per m/s]
    saturation_nm: float = BRAKE_SATURATION_NM


@njit(cache=True)
def brake_command(V: float, V_eq: float, k_brk: float, saturation_nm: float = BRAKE_SATURATION_NM) -> float:
    if not V > V_eq:
        return 0.0
    return pmin(k_brk * (V - V_eq), saturation_nm)
