"""``/api/v1/healthz`` (and ``/healthz``): liveness for people and container health checks; no auth."""

from __future__ import annotations

import time

from fastapi import APIRouter

from ...config import SERVICE
from ...schemas import HealthPublic
from ..deps import StateDep

router = APIRouter(tags=["health"])


@router.get("/healthz", summary="Service health")
def healthz(state: StateDep) -> HealthPublic:
    counts = state.store.counts()
    return HealthPublic(
        status="ok",
        service=SERVICE,
        uptime_s=time.monotonic() - state.started_monotonic,
        n_models=counts["models"],
        n_demonstrations=counts["demonstrations"],
        jobs=state.jobs.counts(),
    )
