"""``md bench`` subcommands, one module each, and the timing and table code they share."""
