"""Fixed frame conventions shared by the simulator, the readers' fixtures and the benches."""
from __future__ import annotations

import numpy as np

# R_base_optical: a REP-103 body frame (x forward, y left, z up) to a REP-103 camera optical frame
# (z forward, x right, y down); columns are the optical axes in body coordinates.
R_BASE_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
R_BASE_OPTICAL.setflags(write=False)
