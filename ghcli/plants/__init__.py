"""The simulated greenhouses controllers run on: ghcli's model on CVODES (with drawn parameter errors) and
GreenLight's greenhouse; ``factory.evaluation_plant`` picks one from the configuration.

A new plant goes here, with a ``step(x, u, d)`` and, if it keeps its own state, ``start``.  Imports the base
modules, ``ghcli.store``, ``ghcli.model``, ``ghcli.weather`` and ``ghcli.solvers``.
"""
