"""Typed contracts: pydantic models of the documents the project hands around.

They sit beside the core rather than in it, so that importing :mod:`app.core` still loads
only numpy and scipy; ``TrackingQA.results_data()`` imports them when it is called.
"""
