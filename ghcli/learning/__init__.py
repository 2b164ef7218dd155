"""The network that imitates the NMPC: its architecture and safe storage, the guard of its trained region, the
fit, and the exports (ONNX, dependency-free C, the compiled CPython extension).

Imports the base modules, ``ghcli.store`` and ``ghcli.model``.
"""
