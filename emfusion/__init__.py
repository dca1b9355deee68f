"""emfusion: terminal-phase AUV docking navigation from an electromagnetic beacon.

Frames and units follow docs/data-contract.md: SI units (tesla, metre, second, radian);
rotations are named ``R_AB`` = frame B expressed in frame A.
"""

import logging

from emfusion._version import __version__

logging.getLogger(__name__).addHandler(logging.NullHandler())
