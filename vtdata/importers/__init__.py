"""Importers of released datasets of the prior work into vtdex stores (each is a ``vtdata`` subcommand)."""
