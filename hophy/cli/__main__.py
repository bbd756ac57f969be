"""``python -m hophy.cli``: the ``hophy`` command."""

from . import main

main()
