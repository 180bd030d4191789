"""The control panel: REST API (``/api/...``), its OpenAPI document and the web page at ``/``.

``orchestrator.http.create_app`` includes ``router(orch)``.
"""

from orchestrator.api.routes import router

__all__ = ["router"]
