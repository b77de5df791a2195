"""trackqa: quality assurance for 6DOF patient tracking systems in radiotherapy.

Layers, each importing only the ones to its left:

    core  <-  hardware, importers  <-  storage, jobs  <-  api  <-  frontend

``app.core`` is pure (numpy and scipy only) so that it can be used from a notebook.
"""

__version__ = "0.1.0"
