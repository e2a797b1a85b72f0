"""Subcommands of the `gemsmpc` CLI, one module each."""
