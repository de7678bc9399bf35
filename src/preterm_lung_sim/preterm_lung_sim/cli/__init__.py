"""Batch command line (``preterm-lung``): one module per group of subcommands."""
