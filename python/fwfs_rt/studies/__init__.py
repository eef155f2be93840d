"""The paper's experiments and the studies that go past it; each writes plots and a CSV
and prints a table (see the ``fwfs-rt`` subcommands)."""
