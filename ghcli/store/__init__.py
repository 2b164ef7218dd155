"""Artifacts and runs: the content-addressed store, cache keys by declaration, the run context, progress, Ctrl-C.

Owns everything about where results live and how a stage reports.  Imports only the base modules
(``ghcli.config``, ``ghcli.errors``).
"""
