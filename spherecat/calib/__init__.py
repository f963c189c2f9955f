"""From images to a calibration: corner detection, sub-pixel refinement, resection and the mirror fit."""
