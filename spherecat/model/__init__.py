"""The core model: camera, mirror, forward and backward projection, the rig, the independent
reference (numpy only; the reference also uses mpmath), and the pose toolkit (:mod:`spherecat.model.poses`,
the one module here built on scipy's Rotation)."""
