"""Subcommands of the ``formctl`` command line; each module has ``add_parser`` and ``main``."""
