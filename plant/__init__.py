"""plant role of the pac loop."""
