"""The built-in planners' names and the modules that define them, importable with nothing
else loaded (a command line's choices); :mod:`planner.base` imports a module at first use."""

#: name -> module of this package that registers it
BUILTIN = {"approx": "approx", "approx-python": "approx", "approx-reference": "approx", "exact": "bnb",
           "bruteforce": "bruteforce"}
