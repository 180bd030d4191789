"""The orchestrator's HTTP app: ``/metrics`` (Prometheus), ``/api/health``, and the control panel's router.

The panel (``orchestrator/api``) is included when its package defines ``router(orch) -> APIRouter``.
"""

from __future__ import annotations

import importlib
import importlib.util
from typing import Any

from fastapi import FastAPI
from fastapi.responses import Response
from prometheus_client import CONTENT_TYPE_LATEST

from orchestrator import metrics
from orchestrator.service import Orchestrator


def create_app(orch: Orchestrator) -> FastAPI:
    """The FastAPI app serving ``orch``."""
    app = FastAPI(title="Tri-System orchestrator", version="1",
                  description="Control panel and metrics of the Tri-System VLA runtime's orchestrator.")

    @app.get("/metrics", include_in_schema=False)
    def prometheus() -> Response:
        return Response(metrics.exposition(), media_type=CONTENT_TYPE_LATEST)

    @app.get("/api/health", tags=["health"])
    def health() -> dict[str, Any]:
        """The orchestrator is up: its agent-link port, connected robots, running tasks."""
        return orch.health()

    if importlib.util.find_spec("orchestrator.api") is not None:
        panel = importlib.import_module("orchestrator.api")
        make_router = getattr(panel, "router", None)
        if callable(make_router):
            app.include_router(make_router(orch))
    return app
