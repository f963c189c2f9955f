"""spherecat: a render-and-verify testbed for a pinhole camera and a spherical mirror.

Conventions, everywhere: millimetres; the OpenCV camera frame (x right, y down,
z forward) with the camera centre at the origin; pixel centres at integer
coordinates; float64; points (..., 3) and pixels (..., 2), broadcasting like numpy.
"""

from .camera import Camera
from .mirror import SphericalMirror
from .project import Status
from .rig import Projection, Rays, Rig

__version__ = "0.1.0"

__all__ = ["Camera", "SphericalMirror", "Rig", "Rays", "Projection", "Status", "__version__"]
