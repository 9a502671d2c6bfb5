"""Subcommands of the ``piezohil`` command line, one module each."""
