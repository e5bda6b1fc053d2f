"""Constants shared by every stage: semantic classes, their palette, data conventions.

Semantic class ids are what `semantic/{i}.png` stores and what the world-reasoning head
predicts on benchmark data. `IGNORE_CLASS` marks pixels without a label.
"""

from __future__ import annotations

SEMANTIC_CLASSES: tuple[str, ...] = (
    "sky",  # 0: rays that hit nothing
    "floor",
    "wall",
    "ceiling",
    "door",
    "furniture",
    "vegetation",
    "vehicle",
    "building",
    "road",
    "sidewalk",
    "terrain",
    "rock",
    "pole",
)
NUM_SEMANTIC_CLASSES = len(SEMANTIC_CLASSES)
CLASS_ID: dict[str, int] = {name: i for i, name in enumerate(SEMANTIC_CLASSES)}
IGNORE_CLASS = 255

# RGB palette (uint8) used by docs and the app to colour semantic maps, one row per class.
SEMANTIC_PALETTE: tuple[tuple[int, int, int], ...] = (
    (135, 206, 235),  # sky
    (128, 64, 128),  # floor
    (70, 70, 70),  # wall
    (190, 153, 153),  # ceiling
    (250, 170, 30),  # door
    (220, 20, 60),  # furniture
    (107, 142, 35),  # vegetation
    (0, 0, 142),  # vehicle
    (102, 102, 156),  # building
    (80, 80, 80),  # road
    (244, 35, 232),  # sidewalk
    (152, 251, 152),  # terrain
    (153, 153, 153),  # rock
    (220, 220, 0),  # pole
)
assert len(SEMANTIC_PALETTE) == NUM_SEMANTIC_CLASSES

# Robot / dataset conventions (GNM): 4 Hz, ~0.25 m per step.
CONTROL_HZ = 4.0
# Upstream processing splits a trajectory where the forward progress of a step is below this.
MIN_FORWARD_PROGRESS_M = 1e-5
# Trajectories shorter than this many frames are dropped (upstream rule).
MIN_TRAJ_LEN = 3
# Training goals: g - t drawn from [N, GOAL_OFFSET_MAX] frames (clipped to the trajectory's end),
# so they cover the rollout episodes (20-60 steps, navwm.eval.episodes; issue 14). Checkpoints whose
# config has no goal offset field were trained with goals up to LEGACY_GOAL_OFFSET_MAX frames ahead.
GOAL_OFFSET_MAX = 64
LEGACY_GOAL_OFFSET_MAX = 20
# Depth PNGs store millimetres in uint16; 0 means "no valid depth" (sky / beyond range).
DEPTH_PNG_SCALE = 1000.0
MAX_DEPTH_M = 65.0
