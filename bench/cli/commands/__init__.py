"""One module per command (or pair of commands): its handler and its ``add_parsers(sub)``."""
