"""Rerun recordings: one documented entity layout (`layout`), the live recorder (`recorder`),
batch simulations in the same layout (`sim_log`), and reading a recording back (`review`).

Importing this package does not import rerun; the submodules do.
"""
