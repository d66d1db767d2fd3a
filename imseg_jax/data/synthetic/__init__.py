"""Synthetic road scenes seen by a moving camera: the project's embedded default data set.

Each frame is a straight street (asphalt with lane markings, pavements, building facades, a distant
skyline, sky) holding 2-8 vehicles, pedestrians and cyclists built from boxes, ray cast twice with a
pinhole camera: at time t (the annotated frame) and at t-1 (its pair), from two poses related by
the ego-motion (forward translation and yaw; some frames have none). Ray casting gives every
pixel's 3D point, so the flow is exact: the point's position at t-1 (objects move rigidly by their
own displacement, the world not at all) projected into the t-1 camera. A root can store instead the
flow OpenCV estimates on the rendered pair (`--flow dis-medium`, ...), computed as
`python -m imseg_jax.infer` computes it on real frames, so a model trains on the flow it will get.

Static and moving objects draw their appearance (shape, size, colour, texture) from the same
distributions, so only motion tells them apart, as on KITTI; class and moving frequencies follow
the KITTI InstanceMotSeg table of static and moving objects per class (`PAPER_COUNTS`). A share of
frames (`negative_fraction`) holds static objects only; every other frame holds at least one
mover. Units are metres and frames (10 Hz); a moving object's flow differs from the static flow of
the ground it stands on by at least `min_separation` px (default `MIN_SEPARATION`) (objects
driving with the ego vehicle, which look nearly still, by at least `MIN_SEPARATION_WITH_EGO` px),
at a 256 px wide image.

  python -m imseg_jax.data.synthetic --out ROOT --num-train 1000 --num-val 200 \
      --height 256 --width 256 --seed 0 [--negative-fraction 0.2] [--flow exact|dis-medium|...] \
      [--realism 0..1] [--workers 2]

`realism` (default 0: these scenes, byte for byte) makes a share of the scenes closer to real
footage: fixed, pole-mounted and slow cameras, walkers and riders with swinging limbs (exact flow
per part) in groups, slow and more occluded movers, more colours, and camera effects on both
frames (blur, vignetting, gain change, sensor noise, JPEG); docs/datasets.md.

The root is in the canonical format of docs/datasets.md: `images/<seq>/000001.png` (frame t),
`pairs/<seq>/000000.png` (frame t-1), `flow/<seq>/000001.flo`, one sequence per frame, and
`synthetic.json` with the arguments that made it. The same arguments give byte-identical files
whatever the worker count.

Modules, each importing only those before it: `camera` (the pinhole camera and poses), `shading`
(noise, textures and lighting), `scene` (the statistics and the sampling of a scene), `raycast`
(casting, shading and `render`), `sensor` (realism's camera effects), `dataset` (`make_frame`,
`generate`, `ensure_synthetic`) and `cli` (the command line, run by `__main__`).
"""

from imseg_jax.data.synthetic.camera import CAMERA_HEIGHT, FOCAL, HORIZON
from imseg_jax.data.synthetic.cli import main
from imseg_jax.data.synthetic.dataset import (FLOWS, MIN_AREA, VERSION, ensure_synthetic,
                                              generate, make_frame, object_annotations,
                                              root_arguments, split_counts, stored_flow)
from imseg_jax.data.synthetic.raycast import (FAR, GROUND, OBJECT_BASE, SKY, WALL_LEFT,
                                              WALL_RIGHT, render)
from imseg_jax.data.synthetic.scene import (MIN_SEPARATION, MIN_SEPARATION_WITH_EGO,
                                            OBJECTS_PER_FRAME, PAPER_COUNTS, REFERENCE_WIDTH,
                                            cell_probabilities, is_negative, sample_scene)

__all__ = ['CAMERA_HEIGHT', 'FAR', 'FLOWS', 'FOCAL', 'GROUND', 'HORIZON', 'MIN_AREA',
           'MIN_SEPARATION', 'MIN_SEPARATION_WITH_EGO', 'OBJECTS_PER_FRAME', 'OBJECT_BASE',
           'PAPER_COUNTS', 'REFERENCE_WIDTH', 'SKY', 'VERSION', 'WALL_LEFT', 'WALL_RIGHT',
           'cell_probabilities', 'ensure_synthetic', 'generate', 'is_negative', 'main',
           'make_frame', 'object_annotations', 'render', 'root_arguments', 'sample_scene',
           'split_counts', 'stored_flow']
