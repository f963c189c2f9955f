"""Rendering with Mitsuba 3: the scene, the sensor model, ground truth and the LLVM choice."""
