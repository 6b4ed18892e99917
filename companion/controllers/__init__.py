"""Controllers: pure objects with ``update(t, state, reference) -> Command``.

* ``paper``    -- the paper's laws (47) and (56) with corrected coefficients,
* ``improved`` -- the same structure with what the paper leaves open, each part switchable,
* ``lqr``      -- a baseline LQR with integral action and the same flat feedforward,
* ``cascade``  -- the outer loop of an autopilot's attitude loop: a pitch setpoint with rate feedforward, and thrust;
  in the 3D world ``Cascade3DController`` (``compute(t, s3, ref3) -> out3``): both horizontal axes, altitude, yaw.
"""

from companion.controllers.base import Command, Controller
from companion.controllers.cascade import CascadeController, CascadeSettings
from companion.controllers.cascade3d import Cascade3DController, Cascade3DSettings
from companion.controllers.lqr import LqrController, LqrSettings
from companion.controllers.sliding import Channel, SlidingModeController, SlidingModeSettings, paper_settings

__all__ = [
    "Cascade3DController", "Cascade3DSettings", "CascadeController", "CascadeSettings",
    "Channel", "Command", "Controller", "LqrController", "LqrSettings",
    "SlidingModeController", "SlidingModeSettings", "paper_settings",
]
