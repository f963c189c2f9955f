"""Central finite differences: the tests' independent reference for analytic Jacobians."""

import numpy as np


def central_difference(fun, x0, h):
    """d fun / d x0 by central differences, (..., len(x0)).

    fun maps a 1-D array to an array; h is one step for every entry, or one per entry.
    """
    x0 = np.asarray(x0, dtype=np.float64)
    steps = np.broadcast_to(np.asarray(h, dtype=np.float64), x0.shape)
    cols = []
    for j in range(x0.size):
        e = np.zeros(x0.size)
        e[j] = steps[j]
        cols.append((fun(x0 + e) - fun(x0 - e)) / (2 * steps[j]))
    return np.stack(cols, axis=-1)
