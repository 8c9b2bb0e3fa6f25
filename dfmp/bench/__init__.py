"""Benchmarks: ``python -m dfmp.bench`` (``make bench``) runs every ``bench/*.py`` module's ``run()``
and prints one table. Figures are measured, never asserted."""
