"""The ``viik`` command's argument parser: every command, its options and their help."""

from __future__ import annotations

import argparse

# The commands, one module per group; build_parser below names them.
from viik.cli.arguments import _port, _quantile, _seed
from viik.cli.scenes_cmd import (
    cmd_rig,
    cmd_scenes_list,
    cmd_scenes_render,
    cmd_scenes_show,
)
from viik.cli.serve_cmd import _version, cmd_serve
from viik.cli.solve_cmd import cmd_inspect, cmd_solve
from viik.cli.training_cmd import (
    cmd_calibrate,
    cmd_data_generate,
    cmd_evaluate,
    cmd_evaluate_rigs,
    cmd_export,
    cmd_field_condition,
    cmd_field_data,
    cmd_field_train,
    cmd_field_validate,
    cmd_train,
)

__all__ = ["build_parser"]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="viik", description=__doc__, formatter_class=_Help)
    parser.add_argument("--version", action="version", version=f"viik {_version()}")
    sub = parser.add_subparsers(dest="command", required=True)

    scenes = sub.add_parser("scenes", help="built-in scenes").add_subparsers(dest="action", required=True)
    p = scenes.add_parser("list", help="the built-in scenes with their measured collision rates")
    p.add_argument("--samples", type=int, default=5000, help="uniform configurations per scene")
    p.add_argument("--seed", type=_seed, default=0, help="seed of those configurations")
    p.add_argument("--measure", action="store_true",
                   help="measure the rates now instead of reading the stored ones (other --samples/--seed do too)")
    p.add_argument("--write", action="store_true", help="with a measurement: store it as the rates to show")
    p.add_argument("--json", action="store_true", help="print the rows as JSON")
    p.set_defaults(func=cmd_scenes_list)
    for name, func, help_text in (("show", cmd_scenes_show, "one PNG with all views"),
                                  ("render", cmd_scenes_render, "one PNG per view + views.json")):
        p = scenes.add_parser(name, help=help_text)
        p.add_argument("scene", help="built-in id (env-1 .. env-10) or a scene .json file")
        p.add_argument("--out", required=True, help="the PNG to write" if name == "show" else "folder for the views")
        p.add_argument("--seed", type=_seed, default=0, help="seed of the lighting and colour jitter")
        p.add_argument("--config", help="robot configuration: 7 joint angles in radians (default: the ready pose, "
                                        "or the nearest collision-free state where it collides)")
        p.add_argument("--rig", default=None, help="a rig file (`viik rig` makes one from ROS camera_info): render "
                                                   "what those cameras would see (default: the model's rig)")
        if name == "show":
            p.add_argument("--scale", type=int, default=1, help="enlarge the sheet this many times")
        p.set_defaults(func=func)

    data = sub.add_parser("data", help="training data").add_subparsers(dest="action", required=True)
    p = data.add_parser("generate", help="label configurations and render image sets (resumable)")
    p.add_argument("--out", required=True)
    p.add_argument("--scenes", default="default", help="'default' or comma-separated scene ids/files")
    p.add_argument("--procedural", type=int, default=20, help="procedural scenes added by 'default'")
    p.add_argument("--configs", type=int, default=200_000, help="configurations per scene")
    p.add_argument("--images", type=int, default=16, help="image sets per scene")
    p.add_argument("--shard-size", type=int, default=100_000)
    p.add_argument("--seed", type=_seed, default=0)
    p.add_argument("--processes", type=int, default=2)
    p.set_defaults(func=cmd_data_generate)

    p = sub.add_parser("train", help="train VisionFlow (resumes from OUT/checkpoint.pt)")
    p.add_argument("--data", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--minutes", type=float, default=60.0, help="wall-clock budget of this run")
    p.add_argument("--total-steps", type=int, default=200_000, help="length of the cosine schedule")
    p.add_argument("--batch", type=int, default=1024)
    p.add_argument("--lr", type=float, default=5e-4)
    p.add_argument("--seed", type=_seed, default=0)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--device", choices=["cpu", "cuda"], default="cpu")
    p.add_argument("--validate-every", type=int, default=1000)
    p.add_argument("--model", help='architecture overrides as JSON, e.g. \'{"blocks": 8, "hidden": 192}\'')
    p.set_defaults(func=cmd_train)

    field = sub.add_parser("field", help="the scene field: distances from images").add_subparsers(
        dest="action", required=True)
    p = field.add_parser("data", help="randomised workcells: image sets, query points, exact distances, labels")
    p.add_argument("--out", required=True)
    p.add_argument("--scenes", type=int, default=1000, help="randomised workcells (seeds 0..N-1)")
    p.add_argument("--builtin-image-sets", type=int, default=8, help="image sets per built-in scene (0: none)")
    p.add_argument("--image-sets", type=int, default=2, help="image sets per workcell")
    p.add_argument("--points", type=int, default=6144, help="query points per image set")
    p.add_argument("--labels", type=int, default=4000, help="FCL-labelled configurations per scene")
    p.add_argument("--seed", type=_seed, default=0)
    p.add_argument("--processes", type=int, default=2)
    p.add_argument("--first-scene", type=int, default=0,
                   help="leave out the workcells before this one (a multiple of --scenes-per-shard): shards identical "
                        "to the whole dataset's, for a stage on workcells the earlier stages never saw")
    p.add_argument("--scenes-per-shard", type=int, default=20, help="workcells per shard file")
    p.add_argument("--shards", type=int, default=None,
                   help="make only this many shards from --first-scene on: one worker's part of a sharded job "
                        "(e.g. a Kubernetes Indexed Job, --first-scene = index x shards x scenes-per-shard)")
    p.add_argument("--default-rig-fraction", type=float, default=0.25,
                   help="share of image sets from the default rig; the others from random rigs of the envelope")
    p.set_defaults(func=cmd_field_data)
    p = field.add_parser("train", help="train the scene field (resumes from OUT/field-checkpoint.pt)")
    p.add_argument("--data", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--minutes", type=float, default=60.0, help="wall-clock budget of this run")
    p.add_argument("--total-steps", type=int, default=12_000, help="length of the cosine schedule")
    p.add_argument("--sets", type=int, default=4,
                   help="image sets per step: the global batch (under torchrun each of N processes takes sets/N)")
    p.add_argument("--points", type=int, default=2048, help="query points per image set and step")
    p.add_argument("--lr", type=float, default=1.5e-3)
    p.add_argument("--warmup-steps", type=int, default=300, help="steps of linear warm-up before the cosine decay")
    p.add_argument("--seed", type=_seed, default=0)
    p.add_argument("--threads", type=int, default=2, help="torch threads per process")
    p.add_argument("--device", choices=["cpu", "cuda"], default="cpu")
    p.add_argument("--validate-every", type=int, default=1000)
    p.add_argument("--val-scenes", type=int, default=40,
                   help="validation workcells: the calibration ones where the dataset has them, else its last N")
    p.add_argument("--log-every", type=int, default=100, help="steps between loss lines")
    p.add_argument("--checkpoint-minutes", type=float, default=3.0, help="minutes between checkpoints")
    p.add_argument("--model", help='architecture overrides as JSON, e.g. \'{"width": 32}\'')
    p.add_argument("--quantile", type=_quantile, default=0.5,
                   help="tau of the pinball loss: 0.5 the median distance (weighted L1); lower predicts a lower "
                        "quantile, conservative where the images leave an obstacle's place uncertain")
    p.add_argument("--calibration-m", type=float, default=0.02,
                   help="calibration error given to the network: each camera moved by up to this (metres)")
    p.add_argument("--calibration-deg", type=float, default=1.0, help="... and turned by up to this (degrees)")
    p.add_argument("--view-dropout", type=float, default=0.3,
                   help="chance that a rig of three or more views loses some of them in a step (never below two)")
    p.add_argument("--init-from", default=None,
                   help="a field checkpoint whose image trunk a fresh run starts from (the fusion starts anew)")
    p.add_argument("--keep-snapshots", action="store_true",
                   help="keep each validation's checkpoint as OUT/field-checkpoint-STEP.pt (for a training curve)")
    p.set_defaults(func=cmd_field_train)
    p = field.add_parser("validate", help="a field checkpoint's L1, IoU and sphere-score AUC on a dataset's "
                                          "validation workcells (its last --val-scenes)")
    p.add_argument("--checkpoint", required=True, help="a scene field checkpoint (field-checkpoint.pt)")
    p.add_argument("--data", required=True, help="the scene-field dataset")
    p.add_argument("--val-scenes", type=int, default=40,
                   help="validation workcells: the calibration ones where the dataset has them, else its last N")
    p.add_argument("--grids", type=int, default=40, help="workcells whose grid scores their labels (AUC)")
    p.add_argument("--threads", type=int, default=2)
    p.set_defaults(func=cmd_field_validate)

    p = field.add_parser("condition", help="condition a trained flow on the scene field (warm start, resumable)")
    p.add_argument("--flow-checkpoint", required=True, help="the flow to start from (viik train's checkpoint)")
    p.add_argument("--field-checkpoint", required=True, help="the trained scene field")
    p.add_argument("--data", required=True, help="the scene-field dataset (its labelled configurations)")
    p.add_argument("--out", required=True)
    p.add_argument("--minutes", type=float, default=30.0)
    p.add_argument("--total-steps", type=int, default=6000)
    p.add_argument("--batch", type=int, default=512)
    p.add_argument("--lr", type=float, default=1e-4)
    p.add_argument("--free-weight", type=float, default=1.0,
                   help="draw collision-free configurations this many times as often (tilts the proposals)")
    p.add_argument("--seed", type=_seed, default=0)
    p.add_argument("--threads", type=int, default=2)
    p.set_defaults(func=cmd_field_condition)

    p = sub.add_parser("export", help="checkpoint -> ONNX encoder + sampler and model.json")
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--model-id", default=None, help="defaults to the output directory's name")
    p.add_argument("--evaluation", default=None, help="evaluation.json to put into the model card")
    p.add_argument("--temperature", type=float, default=1.0, help="default sampling temperature in the card")
    p.add_argument("--field-checkpoint", default=None,
                   help="scene field checkpoint (default: the one the flow was conditioned on)")
    p.add_argument("--env-margin", type=float, default=0.0,
                   help="safety margin (m) of the environment score: larger keeps fewer, safer configurations")
    p.set_defaults(func=cmd_export)

    p = sub.add_parser("evaluate", help="paper-style evaluation of an exported model")
    p.add_argument("--model", required=True, help="model directory (model.json + ONNX)")
    p.add_argument("--out", required=True, help="directory for evaluation.json and evaluation.md")
    p.add_argument("--poses", type=int, default=20, help="test poses per scene")
    p.add_argument("--samples", type=int, default=1000, help="samples per pose")
    p.add_argument("--seed", type=_seed, default=12345)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--scenes", default=None, help="comma-separated built-in scene ids (default: all ten; '' for none)")
    p.add_argument("--unseen", type=int, default=24, help="held-out randomised workcells (every family, 0: none)")
    p.add_argument("--write-card", action="store_true", help="store the summary in the model's model.json")
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser("evaluate-rigs", help="image-only goals under random rigs, calibration error, colour response "
                                             "and mesh obstacles, judged with FCL (viik.evaluation.rig_evaluation)")
    p.add_argument("--model", required=True, help="model directory (model.json + ONNX)")
    p.add_argument("--out", required=True, help="directory for rigs.json and rigs.md")
    p.add_argument("--scenes", type=int, default=12, help="held-out workcells per condition")
    p.add_argument("--targets", type=int, default=8, help="free target poses per workcell")
    p.add_argument("--samples", type=int, default=200, help="goals asked for per target")
    p.add_argument("--seed", type=_seed, default=2026)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--env-margin-m", type=float, default=None, help="the requests' margin (default: the card's)")
    p.set_defaults(func=cmd_evaluate_rigs)

    p = sub.add_parser("calibrate", help="choose the env score's safety margin on the calibration workcells")
    p.add_argument("--model", required=True, help="model directory (model.json + ONNX)")
    p.add_argument("--poses", type=int, default=10, help="targets per calibration workcell")
    p.add_argument("--samples", type=int, default=500, help="solutions per target")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--write-card", action="store_true", help="store the chosen margin in the model's model.json")
    p.add_argument("--keep-margin", type=float, default=None,
                   help="keep this margin (metres, a multiple of 0.005) instead of the rule's pick; the sweep and "
                        "the pick are still recorded")
    p.add_argument("--target-collision", type=float, default=0.025,
                   help="the rule: the smallest margin whose predicted-free goals collide at most this often ...")
    p.add_argument("--min-kept", type=float, default=0.7, help="... while keeping at least this share of the free")
    p.set_defaults(func=cmd_calibrate)

    p = sub.add_parser("serve", help="serve a model over HTTP (POST /v1/solve)", formatter_class=_Help,
                       description="Serve a model over HTTP. Every setting is also a VIIK_* environment variable "
                                   "(README, 'Settings'): VIIK_MODEL_DIR, VIIK_THREADS, VIIK_CHECK_PROCESSES, "
                                   "VIIK_API_KEY, VIIK_ALLOWED_HOSTS, VIIK_MAX_IN_FLIGHT, VIIK_MAX_QUEUE, "
                                   "VIIK_CACHE_SIZE, VIIK_MAX_BODY_BYTES, VIIK_DEFAULT_DEADLINE_MS, ...; a flag "
                                   "given here overrides its variable. The port is bound at once; GET /v1/readyz "
                                   "answers 503 until the model is loaded and warmed up.")
    p.add_argument("--model", default=None, help="model directory (model.json + ONNX) [VIIK_MODEL_DIR; default: the "
                                                 "shipped model]")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (0.0.0.0: every interface)")
    p.add_argument("--port", type=_port, default=8000, help="TCP port (0: any free one)")
    p.add_argument("--threads", type=int, default=None, help="onnxruntime threads [VIIK_THREADS, default 2]")
    p.add_argument("--check-processes", type=int, default=None,
                   help="worker processes for the exact FCL checks [VIIK_CHECK_PROCESSES, default 2]")
    p.add_argument("--api-key", default=None,
                   help="require 'Authorization: Bearer KEY' [VIIK_API_KEY, default: none]; the variable keeps the "
                        "key out of the process list")
    p.add_argument("--allowed-hosts", default=None,
                   help="accepted Host headers, comma-separated [VIIK_ALLOWED_HOSTS, default localhost,127.0.0.1,::1]")
    p.add_argument("--max-in-flight", type=int, default=None,
                   help="solve requests computed at once [VIIK_MAX_IN_FLIGHT, default 2]")
    p.add_argument("--rig", default=None,
                   help="rig file of the cameras of requests that send no rig [VIIK_RIG, default: the model's]")
    p.add_argument("--log-level", default="info", choices=["debug", "info", "warning", "error"],
                   help="log level of the service (the access log is VIIK_LOG_REQUESTS)")
    p.set_defaults(func=cmd_serve)

    p = sub.add_parser("solve", help="ask a running service for IK solutions and print a summary table",
                       formatter_class=_Help,
                       description="POST /v1/solve with the views in --images (a `viik scenes render` folder, or "
                                   "one PNG/JPEG per view named by the view) for each --pose; prints one summary "
                                   "row per pose and, with --out, writes the full response as JSON.")
    p.add_argument("--url", default="http://127.0.0.1:8000", help="the service")
    p.add_argument("--images", required=True, help="folder with one image per view (front.png, left.png, ...)")
    p.add_argument("--pose", type=float, nargs=7, action="append", required=True,
                   metavar=("X", "Y", "Z", "QW", "QX", "QY", "QZ"),
                   help="target TCP pose in the robot base frame: metres and a (w, x, y, z) quaternion; repeat "
                        "for several poses")
    p.add_argument("--xyzw", action="store_true", help="read each --pose quaternion as (x, y, z, w), ROS order")
    p.add_argument("-n", "--n", type=int, default=1000, dest="num_solutions", help="solutions per pose")
    p.add_argument("--refine", action=argparse.BooleanOptionalAction, default=True,
                   help="project onto the exact pose (closed form, LM fallback)")
    p.add_argument("--verify", action="store_true", help="FK errors and, with --scene, exact FCL environment checks")
    p.add_argument("--scene", default=None, help="built-in scene id (env-1 .. env-10) or a scene .json file")
    p.add_argument("--collision-free-only", action="store_true", help="return only collision-free solutions")
    p.add_argument("--seed-configuration", type=float, nargs=7, default=None, metavar="Q",
                   help="the robot's current joint state: results ordered valid first, then nearest to it")
    p.add_argument("--joint-limit-margin", type=float, default=None, help="radians kept from every joint limit")
    p.add_argument("--env-margin-m", type=float, default=None,
                   help="metres of clearance the image prediction demands (default: the model card's)")
    p.add_argument("--seed", type=_seed, default=None, help="makes the sampling reproducible")
    p.add_argument("--timeout", type=float, default=60.0, help="seconds to wait for the response")
    p.add_argument("--api-key", default=None, help="bearer key [default: $VIIK_API_KEY]")
    p.add_argument("--out", default=None, help="write the whole response here as JSON")
    p.add_argument("--rig", default=None, help="rig file of the cameras (default: the views.json of --images where "
                                               "it names one, else the server's rig)")
    p.set_defaults(func=cmd_solve)

    p = sub.add_parser("inspect", help="a picture of what the model sees in a folder of views (no server needed)",
                       description="Draws, per view, the image, the robot's outline at --joint-state through the "
                                   "calibration, the predicted obstacle surface coloured by depth, unobserved space "
                                   "shaded and, with --pose, a handful of goals; below, top-down and side maps of "
                                   "the predicted occupancy (against the exact one with --scene).")
    p.add_argument("--images", required=True, help="a `viik scenes render` folder or one image per view")
    p.add_argument("--rig", default=None, help="rig file (default: the folder's views.json rig, else the model's)")
    p.add_argument("--joint-state", type=float, nargs=7, default=None, metavar="Q",
                   help="the robot's joint state in the images (default: the folder's views.json one)")
    p.add_argument("--pose", type=float, nargs=7, default=None, metavar=("X", "Y", "Z", "QW", "QX", "QY", "QZ"),
                   help="a target whose goals are drawn")
    p.add_argument("--xyzw", action="store_true", help="read the --pose quaternion as (x, y, z, w)")
    p.add_argument("--scene", default=None, help="built-in id or scene .json: exact verdicts and occupancy")
    p.add_argument("--goals", type=int, default=6, help="goals of the target to draw")
    p.add_argument("--seed", type=_seed, default=0)
    p.add_argument("--model", default=None, help="model directory (default: the shipped model)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--out", required=True, help="the PNG to write")
    p.add_argument("--json", default=None, help="also write the data behind the picture here")
    p.set_defaults(func=cmd_inspect)

    p = sub.add_parser("rig", help="add a camera to a rig file from a ROS camera_info YAML and its pose",
                       description="Adds (or replaces, by name) one view in the rig file --out, creating it: the "
                                   "rectified camera of a ROS camera_info YAML (its projection matrix P, else K) "
                                   "and the camera's pose in the robot base frame. Images sent with the rig must be "
                                   "rectified, at camera_info's width and height.")
    p.add_argument("--out", required=True, help="the rig file (JSON) to write or extend")
    p.add_argument("--name", required=True, help="the view's name (the image of this camera is sent under it)")
    p.add_argument("--camera-info", required=True, help="ROS camera_info YAML (camera_calibration's output)")
    p.add_argument("--pose", type=float, nargs=7, required=True, metavar=("X", "Y", "Z", "QW", "QX", "QY", "QZ"),
                   help="T_base_camera: the camera's position (m) and orientation (w, x, y, z) in the base frame")
    p.add_argument("--xyzw", action="store_true", help="read the --pose quaternion as (x, y, z, w), ROS order")
    p.add_argument("--frame", choices=["opencv", "opengl"], default="opencv",
                   help="axes of the camera frame in --pose: opencv (x right, y down, z forward: ROS optical "
                        "frames) or opengl (x right, y up, looking along -z)")
    p.set_defaults(func=cmd_rig)
    for p in _every_parser(parser):
        p.formatter_class = _Help
        for action in p._actions:
            if action.option_strings and not action.help:
                action.help = _COMMON_HELP.get(action.dest)
    return parser


#: Help of the options many commands share.
_COMMON_HELP = {
    "out": "output directory (created; a rerun resumes or overwrites what it wrote)",
    "data": "dataset directory",
    "seed": "random seed (the whole run is reproducible from it)",
    "processes": "worker processes",
    "threads": "torch / onnxruntime threads",
    "device": "where to train",
    "batch": "samples per optimiser step",
    "lr": "peak learning rate (AdamW, warm-up then cosine)",
    "validate_every": "steps between validations (and the log lines)",
    "minutes": "wall-clock budget of this run (a checkpoint is kept; rerun to resume)",
    "total_steps": "length of the cosine schedule",
    "shard_size": "configurations per data shard",
    "checkpoint": "the checkpoint to export",
}


class _Help(argparse.ArgumentDefaultsHelpFormatter):
    """Help that shows every option's default (where it has one: None and False say nothing)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        if action.default in (None, False) or action.default is argparse.SUPPRESS:
            return action.help or ""
        return super()._get_help_string(action)


def _every_parser(parser: argparse.ArgumentParser):
    yield parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                yield from _every_parser(sub)
