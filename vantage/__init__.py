"""Vantage's command line: the top of the house (docs/architecture.md).

``vantage`` (the console script) and ``python -m vantage`` run :func:`vantage.cli.main`.
The subcommands live in :mod:`vantage.commands`; this package may import every other
package (planner, vehicle, mission, ui, bench) and none of them imports it.
"""
