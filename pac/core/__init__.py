"""Core maths: the scenario (the problem), the model, the Kalman filter, the LQ regulator, the
Lainiotis partition and the bank's offline sequences. Pure functions; imports nothing above it."""

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]
"""A float64 numpy array: every vector, matrix and time series of the maths."""
