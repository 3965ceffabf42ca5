"""Query rays shared by the statistical tests of the spheres (not a test module).

Two off-centre rays inside the unit spheres: the first sees the cap of the cap sphere
(L_0 = 1 there), the second looks away from it (L_0 = 0).
"""

import numpy as np

from mcrender.types import Ray

RAYS = Ray(
    np.float32([[0.3, -0.2, -0.4], [0.0, 0.1, 0.2]]),
    np.float32(
        [
            np.array([0.1, 0.05, 1.0]) / np.linalg.norm([0.1, 0.05, 1.0]),
            np.array([0.2, -0.1, -1.0]) / np.linalg.norm([0.2, -0.1, -1.0]),
        ]
    ),
)
