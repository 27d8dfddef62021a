"""Core maths: the scenario (the problem), the model, the Kalman filter, the LQ regulator, the
Lainiotis partition and the bank's offline sequences. Pure functions; imports nothing above it."""

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]
"""A float64 numpy array: every vector, matrix and time series of the maths."""

IntArray = NDArray[np.int64]
"""An int64 numpy array: indices and counts (a moving bank's slots, its newcomers' numbers)."""

BoolArray = NDArray[np.bool_]
"""A boolean numpy array: masks (the hypotheses alive at a tick)."""
