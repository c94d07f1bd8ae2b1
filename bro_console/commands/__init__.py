"""Subcommands of ``bro-console``: one module per command (see :mod:`bro_console.cli`)."""
