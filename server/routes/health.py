"""``GET /health``: liveness for load balancers and the container's HEALTHCHECK (no token)."""

from fastapi import APIRouter, Request

from pipebed.server.deps import SettingsDep
from pipebed.server.models import Health

router = APIRouter(tags=["health"])


@router.get("/health")
def health(request: Request, settings: SettingsDep) -> Health:
    return Health(executor=request.app.state.executor.name, workers=settings.workers)
