"""The central baseline that the sphere model is measured against.

- :mod:`spherecat.baseline.mei`: the Mei-Rives unified model (``cv2.omnidir``'s projection);
- :mod:`spherecat.baseline.fit`: fitting it to chessboard corners (omnidir with retries, SciPy fallback);
- :mod:`spherecat.baseline.evaluate`: both models scored side by side, the ``central.*`` metrics.

The figure is :func:`spherecat.report.figures.central_baseline`.
"""
