"""The served model's card and the Prometheus metrics."""

from __future__ import annotations

from fastapi import APIRouter, Depends
from fastapi.responses import Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from viik.inference import Engine, ModelCard
from viik.service.deps import get_metrics, ready_engine

router = APIRouter(tags=["model"])


@router.get("/model", summary="the model card (model.json); its rig is the one requests without a rig get",
            response_model=ModelCard)
async def model_card(engine: Engine = Depends(ready_engine)) -> ModelCard:
    # The server's rig (viik serve --rig) where one is set, else the model's own.
    return engine.card.model_copy(update={"rig": engine.rig.to_json(), "serving": {"providers": engine.providers}})


metrics_router = APIRouter(tags=["model"])


@metrics_router.get("/metrics", summary="Prometheus metrics", response_class=Response)
async def prometheus(metrics=Depends(get_metrics)) -> Response:
    return Response(generate_latest(metrics.registry), media_type=CONTENT_TYPE_LATEST)
