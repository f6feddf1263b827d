"""The ``calbench`` command (:mod:`bench.cli.main`: the parser and one handler per command).

The top layer: it may import every other part of bench; nothing imports it (``python -m bench`` and the console
script aside). Printing to the terminal belongs here."""
