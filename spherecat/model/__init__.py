"""The core model: camera, mirror, forward and backward projection, the rig, and the independent reference. numpy only."""
