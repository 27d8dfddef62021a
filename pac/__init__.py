"""pac: partitioned adaptive control of AUV heading (Lainiotis partitioning)."""
