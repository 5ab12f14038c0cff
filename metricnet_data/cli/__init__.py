"""Typer apps, one module per command group. No logic beyond parsing arguments and printing."""
