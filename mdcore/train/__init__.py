"""Training denoisers on datasets of grid records."""
