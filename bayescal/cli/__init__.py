"""The ``bayescal`` command line: ``main`` dispatches to one module per group of subcommands, each
importing the library lazily inside its handlers so that ``--help`` stays fast. Only this package
may print, parse arguments or choose exit codes; nothing outside it imports it.
"""
