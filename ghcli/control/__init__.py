"""Controllers and the loop they run in: the control session (one measurement in, one command out), the
simulated closed loop and day, re-planning, the grower's rules, the network controller with its guard and
safety layer, the controller assembly ``evaluate`` and ``ghcli control`` share, protocol 1 and the run log.

A new controller or a bridge's client side goes here.  Imports every package below it (``ghcli.store``,
``ghcli.model``, ``ghcli.weather``, ``ghcli.solvers``, ``ghcli.plants``, ``ghcli.learning``).
"""
