"""fusion role of the pac loop."""
