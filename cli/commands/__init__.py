"""The ``md`` verbs, one module each; each module has a click ``command``."""
