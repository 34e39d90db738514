"""Taxi task (X-Plane 11 TaxiNet stand-in): an aircraft taxiing along a runway centreline.

State (d [m], psi [rad]); initial states and data d in [-10, 10] m, psi in [-0.5, 0.5] rad;
safe while |d| < 12.5 m. Ground speed 5 m/s, wheelbase 5 m, dt 0.05 s, steering +-30 degrees.
Expert: the paper's TaxiNet law phi = -0.74 d - 0.44 psi with d in metres and psi, phi in
DEGREES, i.e. phi [rad] = -(0.74 * pi / 180) d - 0.44 psi. Camera: `scenes.runway`, 8x16 gray.
"""

from __future__ import annotations

import math

from spvt_rl.tasks.path_following import PathFollowingTask, PathParams
from spvt_rl.tasks.scenes.runway import RunwayScene

# phi_deg = -0.74 d_m - 0.44 psi_deg  <=>  phi_rad = -(0.74 pi/180) d_m - 0.44 psi_rad
TAXINET_GAINS = (0.74 * math.pi / 180.0, 0.44)


class TaxiTask(PathFollowingTask):
    name = "taxi"

    # speed, wheelbase, dt, max_steer, d_range, psi_range, beta, expert_gains
    defaults = PathParams(
        5.0, 5.0, 0.05, math.radians(30.0), (-10.0, 10.0), (-0.5, 0.5), 12.5, TAXINET_GAINS
    )

    def build_scenes(self) -> list:
        return [RunwayScene()]
