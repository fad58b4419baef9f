"""Request and response schemas of ``POST /solve`` (the names clients and planners rely on)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from viik.robot.geometry import Finite, Orientation, Pose
from viik.scenes import Scene

__all__ = ["Finite", "Orientation", "Pose", "TargetPose", "RESULT_FIELDS", "ALWAYS_RETURNED", "SolveOptions",
           "SolveRequest", "PoseResult", "Timings", "SolveResponse", "ErrorItem", "ErrorResponse", "Health",
           "Readiness", "InspectRequest", "InspectResponse", "InspectedGoal", "InspectedView"]

# Responses forbid undeclared fields: the service validates every body it sends against
# these models, so a field added in code but not here fails the tests instead of drifting.
_RESPONSE = ConfigDict(extra="forbid")

#: A target pose on the wire (:class:`viik.robot.geometry.Pose`): position [x, y, z] m, orientation {w, x, y, z}.
TargetPose = Pose

#: The per-result fields a request may leave out (``fields``); the others always come back.
RESULT_FIELDS = ("self_collision_score", "env_collision_score", "env_collision_probability",
                 "flow_env_collision_score", "position_error_m", "angular_error_rad", "self_collision",
                 "env_collision", "target_env_score", "best_env_score", "distance_to_seed", "proposal",
                 "unobserved_fraction")
ALWAYS_RETURNED = ("configurations", "valid", "status", "requested", "found")
ResultField = Literal[RESULT_FIELDS]


def _builtin_scene_id(v: str | None) -> str | None:
    """A built-in scene id, or a ValueError that lists them."""
    from viik.scenes import BUILTIN_SCENES

    if v is not None and v not in BUILTIN_SCENES:
        raise ValueError(f"unknown scene_id {v!r}; built-in scenes are {', '.join(BUILTIN_SCENES)}")
    return v


class SolveOptions(BaseModel):
    """Everything of a solve request except the images."""

    model_config = ConfigDict(extra="forbid")
    poses: list[Pose] = Field(min_length=1, max_length=64)
    # Strict: "1000" is not a number of solutions and "yes" is not true.
    num_solutions: int = Field(1000, ge=1, le=10000, strict=True)
    collision_free_only: bool = Field(False, strict=True)
    refine: bool = Field(False, strict=True)
    verify: bool = Field(False, strict=True)
    scene: Scene | None = None
    scene_id: str | None = None
    scene_key: str | None = Field(
        None, pattern=r"^[0-9a-f]{64}$",
        description="instead of the scene: the scene_key of an earlier response of this server, whose scene it still "
                    "has (409 scene_key_unknown when it has not: send the scene again); a mesh of 80 000 faces costs "
                    "about 0.4 s a request to send, parse and prepare")
    seed: int | None = Field(None, ge=0, le=2**63 - 1, strict=True)
    deadline_ms: int | None = Field(None, ge=1, strict=True,
                                    description="stop at the next batch boundary after this many milliseconds and "
                                                "answer what was found (status `deadline`); default and maximum are "
                                                "the server's (VIIK_DEFAULT_DEADLINE_MS, VIIK_MAX_DEADLINE_MS)")
    temperature: float | None = Field(None, gt=0, le=2, allow_inf_nan=False,
                                      description="scale of the flow's base noise; default from the model card")
    seed_configuration: list[Finite] | None = Field(
        None, description="the robot's current joint state (radians, one per joint): each result is ordered valid "
                          "first, then by joint-space distance to it (nearest first), and carries distance_to_seed")
    joint_limit_margin: float = Field(0.0, ge=0, le=0.5, allow_inf_nan=False,
                                      description="radians: a configuration is valid only when every joint is at "
                                                  "least this far inside its limits")
    env_margin_m: float | None = Field(
        None, ge=-0.05, le=0.2, allow_inf_nan=False, strict=True,
        description="metres: the clearance the image prediction demands of every link sphere (default: the model "
                    "card's calibrated margin, GET /v1/model's scene_field.score.margin_m; its calibration.sweep "
                    "lists, per margin, the share of predicted-free goals that collide and of free ones kept). Every "
                    "predicted environment score shifts one for one with it. Lower keeps, with collision_free_only "
                    "and no scene, the goals of a target in a tight space (inside a shelf) that the default margin "
                    "predicts all colliding, at a higher share of predicted-free collisions (README: image-only "
                    "margin); with a scene and verify the exact checks decide either way. 422 for a model without "
                    "a scene field")
    fields: list[ResultField] | None = Field(
        None, max_length=len(RESULT_FIELDS),
        description="the per-result fields to return besides configurations, valid, status, requested and found "
                    "(default: all). A planner that wants the goals alone sends []: the response is a third the size "
                    "and, in map mode, the closed-form goals are not scored (env_collision_score or "
                    "env_collision_probability asks for the scores)")
    rig: dict | None = Field(
        None, description="the cameras the images come from, in the model card's rig format: {\"views\": [{\"name\", "
                          "\"width\", \"height\", \"intrinsics\" (3x3, pixels), \"extrinsics_T_base_camera\" "
                          "(4x4, metres), \"frame\": \"opengl\" | \"opencv\"}]}; 1 to 6 views, 64 to 1920 pixels "
                          "a side. Images must be rectified (undistorted). Default: the server's rig (viik serve "
                          "--rig, VIIK_RIG), else the model's (GET /v1/model's rig; its scene_field.rig_envelope says "
                          "which rigs the model was trained for)")
    unobserved: Literal["occupied", "free"] = Field(
        "occupied", description="how the image prediction treats space that fewer than two views see: as an "
                                "obstacle (default: a goal through it is predicted colliding) or as the field "
                                "predicts it. unobserved_fraction says how much of each goal's arm is there")
    image_key: str | None = Field(
        None, pattern=r"^[0-9a-f]{64}$",
        description="instead of the images: the image_key of an earlier response of this server, whose images it "
                    "still has encoded (409 image_key_unknown when it has not: send the images again)")

    @model_validator(mode="after")
    def _one_scene(self) -> SolveOptions:
        given = [name for name in ("scene", "scene_id", "scene_key") if getattr(self, name) is not None]
        if len(given) > 1:
            raise ValueError(f"give one of scene, scene_id and scene_key, not {' and '.join(given)}")
        return self

    @field_validator("fields")
    @classmethod
    def _distinct_fields(cls, v: list[str] | None) -> list[str] | None:
        if v is not None and len(set(v)) != len(v):
            raise ValueError(f"names a field twice: {sorted({f for f in v if v.count(f) > 1})}")
        return v

    def wants(self, name: str) -> bool:
        """Whether the response carries the per-result field ``name``."""
        return self.fields is None or name in self.fields or name in ALWAYS_RETURNED

    @field_validator("scene_id")
    @classmethod
    def _known_scene(cls, v: str | None) -> str | None:
        return _builtin_scene_id(v)


class SolveRequest(SolveOptions):
    images: dict[str, str] | None = Field(
        None, description="view name -> base64 PNG or JPEG, one per view of the rig, each at its view's width and "
                          "height (or image_key)")

    @model_validator(mode="after")
    def _images_or_key(self) -> SolveRequest:
        if (self.images is None) == (self.image_key is None):
            raise ValueError("give either images or image_key" + (", not both" if self.images is not None else ""))
        return self


class PoseResult(BaseModel):
    model_config = _RESPONSE
    configurations: list[list[float]] = Field(description="n x 7 joint angles, radians")
    self_collision_score: list[float] | None = Field(
        None, description="the flow's self-collision flag output for the raw sample (the paper's score); < 0 means "
                    "predicted free. The exact answer is self_collision")
    env_collision_score: list[float] | None = Field(
        None, description="predicted environment collision of the returned configuration (the refined one when refined), "
                    "from the images: the largest link-sphere penetration into the predicted workcell, metres "
                    "(margin included); < 0 means predicted free")
    env_collision_probability: list[float] | None = Field(
        None, description="sigmoid(env_collision_score / scale): the same prediction as a probability")
    flow_env_collision_score: list[float] | None = Field(
        None, description="the flow's environment flag output for the raw sample (the paper's score); < 0 means "
                          "predicted free")
    position_error_m: list[float] | None = None
    angular_error_rad: list[float] | None = None
    self_collision: list[bool] | None = Field(None, description="exact (FCL), for every returned configuration")
    env_collision: list[bool] | None = Field(None, description="verified (FCL) with verify; null when no scene was given")
    target_env_score: float | None = Field(
        None, description="predicted environment collision of link 7, the hand and the fingers at the target pose (metres, "
                          "< 0 predicted free): the same for every solution of the target, so collision_free_only "
                          "without a scene judges the arm per solution and leaves the hand to this number")
    best_env_score: float | None = Field(
        None, description="collision_free_only judged from the images (no scene, or no verify): the lowest predicted "
                          "environment score (metres, at the request's margin) among all the on-target candidates "
                          "drawn for this target, kept or not; the arm's when refined (the hand's is "
                          "target_env_score). On a short result a positive value is how much lower env_margin_m "
                          "would have to be for the best candidate to be predicted free (its exact self-collision "
                          "still decides). null in the other modes")
    unobserved_fraction: list[float] | None = Field(
        None, description="share of each configuration's link spheres (those scored against the environment) whose "
                          "centre lies in space fewer than two views see; null for a model without a scene field")
    valid: list[bool] = Field(
        description="per configuration: within 1 mm / 0.5 deg of the target, exactly free of self-collision and, "
                    "where checked (a scene and verify), of the environment")
    status: Literal["ok", "partial", "unreachable", "deadline"] = Field(
        description="ok: `found` reached `requested`; partial: fewer valid solutions; unreachable: the target is out "
                    "of the robot's reach (proved by the closed form's sweep of joint 7); deadline: the request's "
                    "deadline (or the client leaving) stopped the search first")
    requested: int
    found: int = Field(description="how many returned configurations are valid")
    distance_to_seed: list[float] | None = Field(
        None, description="with seed_configuration: ||q - seed||_2 of each configuration, radians")
    proposal: list[Literal["flow", "uniform_q7", "guided_q7"]] | None = Field(
        None, description="map mode (collision_free_only, refine, verify and a scene): where each configuration came "
                          "from: the flow; the closed form at a uniformly drawn q7; or the closed form at a q7 drawn "
                          "from cells of the solution set weighted by the image field's predicted arm score and exact "
                          "self-collision (guided_q7). A uniform_q7 or guided_q7 one has no raw flow sample: its "
                          "self_collision_score and flow_env_collision_score are -1, its exact (free) label")


class Timings(BaseModel):
    model_config = _RESPONSE
    decode: float
    encode: float
    sample: float
    refine: float
    score: float = Field(0.0, description="FK, predicted environment scores and exact self-collision")
    verify: float
    total: float


class SolveResponse(BaseModel):
    model_config = _RESPONSE
    model: str
    results: list[PoseResult]
    timings_ms: Timings
    image_cache_hit: bool
    image_key: str = Field(description="names this request's images on this server: send it as image_key instead "
                                       "of the same images again (they are not parsed, sent or hashed again)")
    scene_key: str | None = Field(None, description="names this request's scene on this server (null without one): "
                                                    "send it as scene_key instead of the same scene again")


class ErrorItem(BaseModel):
    model_config = _RESPONSE
    field: str
    message: str


class ErrorResponse(BaseModel):
    model_config = _RESPONSE
    error: str
    detail: list[ErrorItem]


class Health(BaseModel):
    model_config = _RESPONSE
    status: str = Field(description="'alive' while the process serves requests")


class Readiness(BaseModel):
    model_config = _RESPONSE
    status: str = Field(description="'ready' once the model is loaded and warmed up")
    model: str


class InspectRequest(BaseModel):
    """``POST /v1/inspect``: an image set and its rig, optionally the robot's joint state, one
    target and a scene."""

    model_config = ConfigDict(extra="forbid")
    images: dict[str, str] = Field(description="view name -> base64 PNG or JPEG, as POST /v1/solve takes them")
    rig: dict | None = Field(None, description="the cameras of the images, as POST /v1/solve takes it")
    joint_state: list[Finite] | None = Field(
        None, description="the robot's joint state in the images (radians): its outline is drawn through the "
                          "calibration, and calibration_agreement says how well it matches the images")
    pose: Pose | None = Field(None, description="a target: a handful of its image-only goals are drawn")
    goals: int = Field(6, ge=0, le=20, strict=True, description="how many goals of the target to draw")
    scene: Scene | None = None
    scene_id: str | None = None
    seed: int = Field(0, ge=0, le=2**63 - 1, strict=True)

    @model_validator(mode="after")
    def _one_scene(self) -> InspectRequest:
        if self.scene is not None and self.scene_id is not None:
            raise ValueError("give one of scene and scene_id, not both")
        return self

    @field_validator("scene_id")
    @classmethod
    def _known_scene(cls, v: str | None) -> str | None:
        return _builtin_scene_id(v)


class InspectedGoal(BaseModel):
    model_config = _RESPONSE
    configuration: list[float]
    env_collision_score: float = Field(description="predicted from the images (m, margin included); < 0 free")
    predicted_free: bool
    self_collision: bool
    env_collision: bool | None = Field(description="exact (FCL) with a scene, else null")
    valid: bool


class InspectedView(BaseModel):
    model_config = ConfigDict(extra="allow")
    name: str
    width: int
    height: int
    calibration_agreement: float | None = Field(
        None, description="gradient on the robot's projected outline over gradient beside it: about 1 when the "
                          "outline misses the robot (a calibration or joint-state error), well above 1 when it "
                          "follows it; null without a joint state")


class InspectResponse(BaseModel):
    model_config = _RESPONSE
    model: str
    picture_png: str = Field(description="base64 PNG: per view the image, the robot's outline, the predicted "
                                         "obstacle surface coloured by depth, unobserved space shaded, the goals; "
                                         "below, top-down and side maps of predicted (and exact) occupancy")
    views: list[InspectedView]
    goals: list[InspectedGoal]
    calibration_agreement: float | None = Field(description="the median of the views' agreements (null without "
                                                            "a joint state)")
    unobserved_share: float = Field(description="share of the field's grid that fewer than two views see")
    occupancy: dict | None = Field(description="with a scene: IoU of predicted and exact occupancy per map")
    image_key: str
    timings_ms: dict[str, float]
