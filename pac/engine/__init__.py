"""The in-process vectorized engine: Monte Carlo runs, summaries, the output files, figures."""
