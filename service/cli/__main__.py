"""``python -m service.cli``: the `ipp` CLI."""

from service.cli import main

main()
