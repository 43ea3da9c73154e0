"""Built-in extractor plugins."""
