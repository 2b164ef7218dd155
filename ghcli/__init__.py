"""ghcli: two-level optimal greenhouse climate control (economic day plan, tracking NMPC, imitating network)."""

from importlib.metadata import PackageNotFoundError, version

from ghcli import kernels

kernels.pin()  # before NumPy or PyTorch load: CPU-independent kernels (ghcli.kernels)

try:
    __version__ = version("ghcli")
except PackageNotFoundError:  # a source tree that was never installed
    __version__ = "0+unknown"
