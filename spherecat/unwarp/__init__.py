"""Omnidirectional outputs of a calibrated rig: panoramas and virtual perspective views.

``maps`` computes cv2.remap tables by the exact forward projection against an assumed
depth surface (numpy and the core model only); ``cli`` is ``spherecat unwarp``.
"""
