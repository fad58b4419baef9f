"""Cameras and what the images say: the rig, rendering, photometric effects, the scene field and
the environment score it gives."""
