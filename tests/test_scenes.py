"""Scene tests: families build deterministically with valid classes, materials, occupancy and
textured frames; the builder's occupancy follows footprints inflated by the robot radius."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy import ndimage

from navwm.constants import CLASS_ID, NUM_SEMANTIC_CLASSES
from navwm.render import CameraIntrinsics, Renderer
from navwm.scenes import FAMILIES, BuilderConfig, Material, SceneBuilder, build_scene, display_mesh, scene_digest
from navwm.scenes.textures import MaterialTable, evaluate

FLOOR = Material("floor", "checker", (0.6, 0.6, 0.6), (0.3, 0.3, 0.3), 0.5)
WALL = Material("wall", "plain", (0.7, 0.7, 0.7), (0.6, 0.6, 0.6), 1.0)


@pytest.fixture(scope="module")
def scenes() -> dict:
    return {name: build_scene(name, 0) for name in FAMILIES}


def test_family_registry():
    assert {"office", "warehouse", "park", "street", "forest"} <= set(FAMILIES)
    for name, info in FAMILIES.items():
        assert info.name == name and info.role in ("seen", "unseen") and info.description
    assert FAMILIES["forest"].role == "unseen"
    assert FAMILIES["office"].indoor and FAMILIES["warehouse"].indoor
    assert not FAMILIES["park"].indoor and not FAMILIES["street"].indoor and not FAMILIES["forest"].indoor


@pytest.mark.parametrize("family", list(FAMILIES))
def test_family_deterministic_and_seed_dependent(scenes, family):
    digest = scene_digest(scenes[family])
    assert scene_digest(build_scene(family, 0)) == digest
    assert scene_digest(build_scene(family, 1)) != digest


@pytest.mark.parametrize("family", list(FAMILIES))
def test_family_faces_classes_materials(scenes, family):
    s = scenes[family]
    n_faces = len(s.mesh.faces)
    assert 0 < n_faces < 30_000
    assert s.face_class.shape == (n_faces,) and s.face_class.dtype == np.uint8
    assert s.face_material.shape == (n_faces,)
    assert s.face_class.min() >= 1 and s.face_class.max() < NUM_SEMANTIC_CLASSES  # no face is "sky"
    assert s.face_material.min() >= 0 and s.face_material.max() < len(s.materials)
    MaterialTable.from_materials(s.materials)  # every material validates
    has_ceiling = bool((s.face_class == CLASS_ID["ceiling"]).any())
    assert has_ceiling == FAMILIES[family].indoor == s.indoor
    assert s.family == family and s.seed == 0
    assert s.camera_height == pytest.approx(0.5) and s.robot_radius == pytest.approx(0.3)


@pytest.mark.parametrize("family", list(FAMILIES))
def test_family_occupancy(scenes, family):
    occ = scenes[family].occupancy
    grid = occ.occupied
    gy, gx = grid.shape
    assert occ.resolution == pytest.approx(0.1)
    assert 20.0 <= gx * occ.resolution <= 50.0 and 20.0 <= gy * occ.resolution <= 50.0
    # The border is blocked, so the robot never reaches (or sees) the world's edge.
    assert grid[0].all() and grid[-1].all() and grid[:, 0].all() and grid[:, -1].all()
    free = ~grid
    assert 0.3 < free.mean() < 0.95
    # Nearly all free space is one connected region, so routes exist between random free points.
    labels, n = ndimage.label(free, ndimage.generate_binary_structure(2, 2))
    sizes = np.bincount(labels.ravel())[1:]
    assert sizes.max() >= 0.97 * free.sum()
    main = np.argwhere(labels == np.argmax(sizes) + 1)
    extent = (main.max(axis=0) - main.min(axis=0)) * occ.resolution
    assert extent.min() > 15.0  # the connected region spans the scene


@pytest.mark.parametrize("family", list(FAMILIES))
def test_family_frames_have_texture(scenes, family):
    """Every frame carries high-frequency detail: mean |horizontal gradient| well above flat."""
    s = scenes[family]
    k = CameraIntrinsics.from_fov(32, 32, 90.0)
    rng = np.random.default_rng(123)
    free = np.argwhere(~s.occupancy.occupied)
    xy = s.occupancy.cell_to_world(free[rng.integers(len(free), size=8)])
    poses = np.concatenate([xy, rng.uniform(-np.pi, np.pi, (8, 1))], axis=1)
    out = Renderer(s).render(poses, k)
    rgb = out.rgb.astype(np.float32)
    grad = np.abs(np.diff(rgb, axis=2)).mean(axis=(1, 2, 3))  # (8,) grey levels per pixel step
    # Measured at seed 0: minimum ~1.2, median ~6 over 192 random frames per family.
    assert grad.min() > 0.8, grad
    assert np.median(grad) > 2.5, grad
    assert (rgb.std(axis=(1, 2, 3)) > 5.0).all()
    assert (out.depth > 0).mean() > 0.4  # most pixels hit geometry at a valid depth
    assert len(np.unique(out.semantic)) >= 3


def test_unknown_family_and_bad_seed():
    with pytest.raises(ValueError, match="'moon'.*office"):
        build_scene("moon", 0)
    with pytest.raises(ValueError, match="seed=-1"):
        build_scene("office", -1)


def test_builder_single_box_occupancy_inflated_by_radius():
    b = SceneBuilder("box", config=BuilderConfig(robot_radius=0.3, resolution=0.1))
    b.add_quad((0.0, 0.0), (10.0, 10.0), 0.0, "floor", FLOOR)
    b.add_box_bounds((4.0, 4.0, 0.0), (6.0, 5.0, 0.8), "furniture", WALL)
    s = b.build()
    occ = s.occupancy
    assert occ.occupied.shape == (100, 100)
    assert not occ.is_free(np.array([5.0, 4.5]))  # on the box
    assert not occ.is_free(np.array([3.8, 4.5]))  # 0.2 m from its edge < robot radius
    assert not occ.is_free(np.array([5.0, 5.25]))
    assert occ.is_free(np.array([3.55, 4.5]))  # 0.45 m away: the robot's disc fits
    assert occ.is_free(np.array([5.0, 5.45]))
    assert occ.is_free(np.array([1.0, 1.0])) and not occ.is_free(np.array([0.02, 5.0]))  # border
    # The walkable floor alone blocks nothing but the border.
    assert occ.occupied[5:-5, 5:30].sum() == 0  # x in [0.5, 3.0): far from the box
    assert np.array_equal(s.face_class[:2], [CLASS_ID["floor"]] * 2)
    assert (s.face_class[2:] == CLASS_ID["furniture"]).all()


def test_builder_high_and_thin_primitives():
    b = SceneBuilder("misc")
    b.add_quad((0.0, 0.0), (10.0, 10.0), 0.0, "floor", FLOOR)
    b.add_box_bounds((2.0, 2.0, 1.5), (4.0, 4.0, 2.0), "furniture", WALL)  # a shelf above 1 m: passable
    b.add_cylinder((7.0, 7.0), 0.03, 3.0, "pole", WALL)  # thinner than a cell: still blocks
    b.add_ellipsoid((7.0, 2.0, -0.2), (0.8, 0.8, 0.4), "terrain", WALL, blocks=True)  # mound that blocks
    occ = b.build().occupancy
    assert occ.is_free(np.array([3.0, 3.0]))
    assert not occ.is_free(np.array([7.0, 7.0])) and not occ.is_free(np.array([7.25, 7.0]))
    assert occ.is_free(np.array([7.45, 7.0]))
    assert not occ.is_free(np.array([7.0, 2.0]))


def test_builder_wall_door_opening():
    b = SceneBuilder("door")
    b.add_quad((0.0, 0.0), (10.0, 6.0), 0.0, "floor", FLOOR)
    ids = b.add_wall((0.0, 3.0), (10.0, 3.0), WALL, height=2.5, thickness=0.12, openings=[(5.0, 1.4, 0.0, 2.1)])
    assert len(ids) == 3  # left piece, lintel, right piece
    occ = b.build().occupancy
    assert occ.is_free(np.array([5.0, 3.0]))  # the robot fits through the 1.4 m door
    assert not occ.is_free(np.array([2.0, 3.0])) and not occ.is_free(np.array([8.0, 3.0]))


def test_builder_rejects_bad_input():
    b = SceneBuilder("bad")
    with pytest.raises(ValueError, match="'lava'"):
        b.add_box((0, 0, 0), (1, 1, 1), "lava", WALL)
    with pytest.raises(ValueError, match="'sky'"):
        b.add_box((0, 0, 0), (1, 1, 1), "sky", WALL)
    with pytest.raises(ValueError, match="size"):
        b.add_box((0, 0, 0), (1, 0, 1), "wall", WALL)
    with pytest.raises(ValueError, match="'zigzag'"):
        b.add_box((0, 0, 0), (1, 1, 1), "wall", Material("z", "zigzag", (0, 0, 0), (1, 1, 1), 1.0))
    with pytest.raises(ValueError, match="scale"):
        b.material(Material("neg", "plain", (0, 0, 0), (1, 1, 1), -1.0))
    b.material(WALL)
    with pytest.raises(ValueError, match="'wall'"):
        b.material(Material("wall", "checker", (0, 0, 0), (1, 1, 1), 1.0))
    with pytest.raises(ValueError, match="no primitives"):
        SceneBuilder("empty").build()
    with pytest.raises(ValueError, match="robot_radius"):
        BuilderConfig(robot_radius=0.0)


def test_textures_are_world_anchored_and_planar():
    """The same world point has the same albedo whatever the pixel; planar projection picks
    (y, z) for x-facing walls, so a wall's texture does not depend on x."""
    table = MaterialTable.from_materials([Material("b", "brick", (0.7, 0.3, 0.2), (0.9, 0.9, 0.9), 0.25)])
    pts = np.array([[5.0, 0.3, 1.1], [5.0, 0.3, 1.1], [9.0, 0.3, 1.1]], np.float32)
    nrm = np.array([[-1.0, 0.0, 0.0], [-1.0, 0.0, 0.0], [1.0, 0.0, 0.0]], np.float32)
    col = evaluate(table, np.zeros(3, np.int64), pts, nrm)
    torch.testing.assert_close(torch.from_numpy(col[0]), torch.from_numpy(col[2]), rtol=0, atol=1e-6)
    assert col.dtype == np.float32 and col.min() >= 0 and col.max() <= 1
    # A far (large-footprint) sample of a checker fades to the mean of its two colours.
    chk = MaterialTable.from_materials([Material("c", "checker", (1.0, 1.0, 1.0), (0.0, 0.0, 0.0), 0.1, {"grain": 0.0})])
    far = evaluate(chk, np.zeros(1, np.int64), pts[:1], nrm[:1], footprint=np.array([5.0], np.float32))
    torch.testing.assert_close(torch.from_numpy(far), torch.full((1, 3), 0.5), rtol=0, atol=1e-6)


def test_display_mesh_drops_ceiling_and_colours_faces(scenes):
    s = scenes["office"]
    dm = display_mesh(s)
    n_ceiling = int((s.face_class == CLASS_ID["ceiling"]).sum())
    assert n_ceiling > 0 and len(dm.faces) == len(s.mesh.faces) - n_ceiling
    colors = np.asarray(dm.visual.face_colors)
    assert colors.shape == (len(dm.faces), 4) and colors.dtype == np.uint8
    assert len(np.unique(colors[:, :3], axis=0)) > 10
    assert len(display_mesh(s, drop_ceiling=False).faces) == len(s.mesh.faces)
    assert len(s.mesh.faces) == len(s.face_class)  # the scene itself is untouched
