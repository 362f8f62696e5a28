"""Subcommands of `cell`, one module per group."""
