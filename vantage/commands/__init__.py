"""The ``vantage`` subcommands, one module per room they drive.

Each module has ``register(subparsers)``, and sets ``func(args) -> int`` on the parsers it
adds; :mod:`vantage.cli` imports them all (a module that fails to import is a bug, and the
command line says so with the traceback).

* :mod:`.plan` - ``plan``, ``scenes``, ``count-paths`` (planner/)
* :mod:`.vehicle` - ``sim``, ``fly`` (vehicle/)
* :mod:`.mission` - ``serve``, ``demo``, ``publish``, ``command``, ``journal``, ``scenario`` (mission/)
* :mod:`.console` - ``console`` (ui/)
* :mod:`.bench` - ``bench`` (bench/)
"""
