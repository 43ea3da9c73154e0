"""The ``md`` command line."""
