"""The closed loop's contact model: a step into a wall slides along it, never penetrates, and
says it touched; free steps are untouched."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from navwm.eval.contact import ContactModel
from navwm.scenes.scene import OccupancyGrid

RES = 0.1


def grid_with_wall() -> OccupancyGrid:
    """10 m x 10 m, origin (0, 0); a wall of cells x in [6, 7) m over y in [2, 8) m, and a round
    obstacle of radius 0.8 m at (3, 7)."""
    occ = np.zeros((100, 100), bool)
    occ[20:80, 60:70] = True
    yy, xx = (np.mgrid[0:100, 0:100] + 0.5) * RES
    occ |= (xx - 3.0) ** 2 + (yy - 7.0) ** 2 <= 0.8**2
    return OccupancyGrid(occupied=occ, origin=np.zeros(2), resolution=RES)


def close(a, b, atol):
    torch.testing.assert_close(torch.as_tensor(np.asarray(a, np.float64)), torch.as_tensor(np.asarray(b, np.float64)), atol=atol, rtol=0)


def test_free_step_is_unchanged():
    cm = ContactModel(grid_with_wall())
    r = cm.move((1.0, 1.0), (1.2, 1.15))
    assert not r.contact and r.slide_m == 0.0
    close(r.position, (1.2, 1.15), 1e-12)


def test_diagonal_step_into_a_wall_slides_along_it():
    cm = ContactModel(grid_with_wall())
    # From 0.1 m before the wall's face (x = 6), a 0.3 m step at 45 degrees into it.
    start = np.array([5.9, 4.0])
    target = start + 0.3 * np.array([np.cos(np.pi / 4), np.sin(np.pi / 4)])
    r = cm.move(start, target)
    assert r.contact
    assert r.position[0] < 6.0 and bool(cm.grid.is_free(r.position))  # not through the wall
    # The normal of the face is -x: the x part of the rest is removed, the y part kept, so the
    # robot ends (to within one sample) at the face with the whole y motion of the step.
    close(cm.normal(r.position), (-1.0, 0.0), 1e-12)
    close(r.position, (6.0, target[1]), cm.sample_m + 1e-9)
    assert r.slide_m > 0.1


def test_head_on_step_stops_at_the_wall():
    cm = ContactModel(grid_with_wall())
    r = cm.move((5.8, 5.0), (6.1, 5.0))
    assert r.contact and r.slide_m < 1e-9  # nothing tangential to keep
    assert 6.0 - cm.sample_m - 1e-9 <= r.position[0] < 6.0


@pytest.mark.parametrize("seed", [0, 1])
def test_random_steps_never_penetrate_and_never_gain_length(seed):
    grid = grid_with_wall()
    cm = ContactModel(grid)
    rng = np.random.default_rng(seed)
    free = np.argwhere(~grid.occupied)
    contacts = 0
    for _ in range(300):
        a = grid.cell_to_world(free[rng.integers(len(free))]) + rng.uniform(-0.04, 0.04, 2)
        b = a + rng.uniform(-0.6, 0.6, 2)
        r = cm.move(a, b)
        contacts += r.contact
        # The executed path, start -> stop point -> end of the slide, is free at a fine sampling.
        t = np.linspace(0, 1, 200)[:, None]
        assert grid.is_free(a + t * (r.stop - a)).all() and grid.is_free(r.stop + t * (r.position - r.stop)).all()
        assert np.linalg.norm(r.position - a) <= np.linalg.norm(b - a) + 1e-9
        if not r.contact:
            assert grid.is_free(a + t * (b - a)).all()
            close(r.position, b, 1e-12)
    assert contacts > 10  # the sample did hit things


def test_start_inside_an_obstacle_does_not_move():
    cm = ContactModel(grid_with_wall())
    r = cm.move((6.5, 5.0), (5.0, 5.0))
    assert r.contact and r.slide_m == 0.0
    close(r.position, (6.5, 5.0), 0)


def test_round_obstacle_normal_points_away_from_its_centre():
    cm = ContactModel(grid_with_wall())
    # Just right of the circle at (3, 7), radius 0.8: the normal points roughly +x.
    n = cm.normal(np.array([3.85, 7.0]))
    assert n[0] > 0.9 and abs(np.linalg.norm(n) - 1) < 1e-12


def test_bad_sample_fraction():
    with pytest.raises(ValueError, match="sample_frac"):
        ContactModel(grid_with_wall(), sample_frac=0)
