"""Synthetic scenes with exact ground truth: a small numpy ray-caster.

Used by the tests, the bundled example video, on-the-fly training data (thousands of random
scenes, one per seed) and the benchmarks. Rendering is numpy only; OpenCV is used only to
write files.

Conventions (the project's: the README's Outputs)
-------------------------------------------------
- **World frame**: metres, **y axis pointing down** (along gravity), x and z horizontal. The
  floor / ground is the plane y = 0 and everything above it has y < 0. With this choice a
  level camera looking along +z has the identity rotation.
- **Camera axes**: OpenCV, x right, y down, z forward.
- **Poses**: `world_from_cam` (frame, 4, 4) float64 maps camera coordinates to world
  coordinates, X_world = R @ X_cam + t.
- **Intrinsics**: K (3, 3) in pixels at (height, width); pixel (row i, col j) has its centre at
  (x = j + 0.5, y = i + 0.5), and the ray of pixel (i, j) goes through K^-1 [j + 0.5, i + 0.5, 1].
- **Depth** is **z-depth**: the camera-frame z of the first surface hit along the pixel-centre
  ray (not the distance along the ray). It is exact for the analytic geometry (float64 ray
  casting, stored as float32), finite and > 0 for every pixel: each scene is closed (room walls,
  or a ground plane inside a far backdrop sphere).
- **Textures** are solid (3-D, world-space) procedural textures, so a surface point has the same
  colour in every view: equal-amplitude multi-octave value noise (a random 32^3 lattice table,
  decorrelated per octave and per scene by random rotations and offsets), per-object colour
  palettes, noise spots, stripes and checks. They are band-limited per pixel: each octave fades
  out as its lattice cell shrinks below ~3 pixels of the pixel's footprint on the surface (from
  z-depth and surface slant), so there is no visible texture aliasing at any resolution. That
  fade is the only view dependence (it changes slowly with distance; negligible between nearby
  frames).
- **Shading** is Lambertian from one fixed directional light plus ambient, with no shadows and
  no specular term, so brightness constancy holds between frames.
- **Scenes** (`make_scene`): "room" (inside of a long box with furniture along the walls) and
  "ground" (a ground plane with objects inside a far backdrop sphere), each with a central object
  on a pedestal. Cameras (`make_trajectory`) move only inside the scene's free region, which no
  object but the central one enters, and keep away from the central object.

Shapes use the vocabulary `frame`, `height`, `width`, `point`, `xyz=3`.

The package: `scenes` (the description, the random scenes, free space), `rendering` (the ray
caster), `trajectories` (camera paths, `render_sequence`, `write_sequence`).
"""

from .rendering import render_views
from .scenes import SCENE_KINDS, Material, Primitive, Scene, intrinsics_from_fov, make_scene, scene_clearance
from .trajectories import (
    TRAJECTORY_KINDS,
    SyntheticSequence,
    make_trajectory,
    render_sequence,
    rolling_shutter,
    rolling_shutter_maps,
    rotational_blur,
    write_sequence,
)

__all__ = ["SCENE_KINDS", "TRAJECTORY_KINDS", "Material", "Primitive", "Scene", "SyntheticSequence", "intrinsics_from_fov",
           "make_scene", "make_trajectory", "render_sequence", "render_views", "rolling_shutter", "rolling_shutter_maps",
           "rotational_blur", "scene_clearance", "write_sequence"]
