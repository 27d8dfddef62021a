"""Core maths: the scenario (the problem), the model, the Kalman filter, the LQ regulator, the
Lainiotis partition and the bank's offline sequences. Pure functions; imports nothing above it."""
