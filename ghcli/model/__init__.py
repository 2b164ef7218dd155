"""The greenhouse and crop model as one pure function, its discretisations, the economics (S = V - L), and the
named vectors x, u, d and the network input w.

Used by the planner, the NMPC and the plant alike.  Imports only the base modules.
"""
