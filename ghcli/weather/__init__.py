"""Weather records (bundled and a user's files, canonical units, day slices) and the seeded forecast-error model.

Imports the base modules and ``ghcli.model`` (saturation humidity).
"""
