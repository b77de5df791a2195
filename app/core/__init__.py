"""Pure analysis core: transforms, protocols, calibration, evaluation, tolerances, simulation.

Nothing in this package performs file, network, database or serial I/O.
"""
