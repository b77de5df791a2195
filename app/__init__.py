"""trackqa: quality assurance for 6DOF patient tracking systems in radiotherapy.

Layers, each importing only the ones below it (docs/architecture.md):

    cli
    api | agent
    jobs | settings
    storage | qa
    importers | hardware | reports | contracts
    core | records | resources

``app.core`` is pure (numpy and scipy only); ``app.qa.TrackingQA`` runs it on one session,
from a notebook as from the service. The layers are an import-linter contract
(``[tool.importlinter]`` in pyproject.toml), checked by ``make lint``.
"""

__version__ = "0.1.0"
