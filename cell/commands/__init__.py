"""Subcommands of ``layup``; each module registers one parser and its handler."""
