"""One router per resource, all mounted under ``/api/v1`` by :func:`app.api.create_app`."""
