"""Built-in shape plugins."""
