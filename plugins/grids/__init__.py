"""Built-in grid plugins."""
