"""Client SDK for the viik service: ``Client`` and ``AsyncClient`` with the same methods.

Example:
    >>> from viik_client import Client, Pose, load_views
    >>> with Client("http://127.0.0.1:8000") as client:
    ...     result = client.solve(load_views("views/"), [Pose((0.4, 0.0, 0.4), (0.0, 1.0, 0.0, 0.0))],
    ...                           num_solutions=1000, refine=True, verify=True, scene_id="env-3")
    ...     goals = result.results[0].collision_free()
"""

from viik_client.client import ROUTE_HEADER, AsyncClient, Client
from viik_client.errors import ViikError
from viik_client.models import ModelCard, Pose, PoseResult, SolveResult, Timings, load_rig, load_views

__version__ = "0.3.0"

__all__ = ["Client", "AsyncClient", "ViikError", "Pose", "PoseResult", "SolveResult", "Timings", "ModelCard",
           "load_views", "load_rig", "ROUTE_HEADER", "__version__"]
