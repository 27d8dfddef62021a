"""workers role of the pac loop."""
