"""What ``evaluate`` computes from controllers and days: every controller's runs on one day (same plant, same
weather), their summary (means, 95 % confidence intervals, paired differences, the imitation gap) and the one
table both the terminal and ``results.md`` show.

A new comparison or score goes here.  Imports every package below it (up to ``ghcli.control``).
"""
