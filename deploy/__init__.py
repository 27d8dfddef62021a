"""deploy role of the pac loop."""
