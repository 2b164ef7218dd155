"""``ghcli control``: the evaluated controller as a running service for a greenhouse (``runtime``), its planning
worker (``planning``) and the two ways it talks (``serve``: standard streams and HTTP)."""
