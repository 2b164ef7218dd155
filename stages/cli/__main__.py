"""``python -m stages.cli``: the command line (what ``ghcli`` runs)."""

from stages.cli import main

main()
