"""How the flow sees a target's position: centred on the Panda's workspace and scaled,

    p' = (p - c) / s,   c = (0, 0, 0.35) m,   s = 0.6 m,

so its inputs are of order one (the orientation enters as the rotation matrix's rows,
already in [-1, 1]). The trained networks bake these in; the model card records them.

Example:
    >>> [round((p - c) / POSITION_SCALE_M, 3) for p, c in zip((0.6, 0.0, 0.35), POSITION_CENTRE_M)]
    [1.0, 0.0, 0.0]
"""

from __future__ import annotations

__all__ = ["POSITION_CENTRE_M", "POSITION_SCALE_M"]

POSITION_CENTRE_M = (0.0, 0.0, 0.35)
POSITION_SCALE_M = 0.6
