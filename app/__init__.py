"""trackqa: quality assurance for 6DOF patient tracking systems in radiotherapy.

Layers, each importing only the ones to its left:

    core  <-  hardware, importers  <-  storage, jobs  <-  api  <-  frontend

``app.core`` is pure (numpy and scipy only); ``app.qa.TrackingQA`` runs it on one session,
from a notebook as from the service. The layers are an import-linter contract
(``.importlinter``), checked by ``make lint``.
"""

__version__ = "0.1.0"
