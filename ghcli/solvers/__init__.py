"""The optimisers: the day planner (economic OCP, IPOPT), the tracking NMPC (sqpmethod), the offset-free NMPC's
estimator, their named vector layouts, and the compiled solvers kept in the store with one cache per process.

A new estimator that solves an NLP on the model (``ghcli identify``'s) goes here.  Imports the base modules,
``ghcli.store``, ``ghcli.model`` and ``ghcli.weather``.
"""
