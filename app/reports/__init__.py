"""Session reports: a PDF per session for the service, the CLI and notebooks.

This package sits beside the storage layer: it imports ``app.core`` and ``app.records``
only, and reads plain result documents (the JSON of ``docs/architecture.md``) plus a little
context (device, site, sign-off), so the same report comes from the API,
``trackqa analyze --pdf`` and ``TrackingQA.publish_pdf``. reportlab and matplotlib are
imported when a report is drawn, never at import time.
"""

from __future__ import annotations
