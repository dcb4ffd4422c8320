"""Exact tests of labelgen.raytrace (raytrace, segment_cells) and labelgen.grid.GridSpec."""
from __future__ import annotations

import numpy as np
import pytest

from labelgen.grid import DEFAULT_GRID, FREE, OCCUPIED, UNOBSERVED, GridSpec
from labelgen.raytrace import raytrace, segment_cells

F, O, U = FREE, OCCUPIED, UNOBSERVED


def cells(r0, c0, dr, dc, t1, rows, cols):
    out_r = np.empty(rows + cols + 2, np.int64)
    out_c = np.empty(rows + cols + 2, np.int64)
    n = segment_cells(float(r0), float(c0), float(dr), float(dc), float(t1), rows, cols, out_r, out_c)
    return list(zip(out_r[:n].tolist(), out_c[:n].tolist()))


# ---------------------------------------------------------------- segment_cells

def test_segment_horizontal():
    # along a row: (2.5, 1.5) -> (2.5, 5.5)
    assert cells(2.5, 1.5, 0, 1, 4.0, 10, 10) == [(2, 1), (2, 2), (2, 3), (2, 4), (2, 5)]
    # backwards along the row
    assert cells(2.5, 5.5, 0, -1, 4.0, 10, 10) == [(2, 5), (2, 4), (2, 3), (2, 2), (2, 1)]


def test_segment_vertical():
    assert cells(0.5, 3.5, 1, 0, 3.0, 10, 10) == [(0, 3), (1, 3), (2, 3), (3, 3)]
    assert cells(7.5, 3.5, -2, 0, 1.0, 10, 10) == [(7, 3), (6, 3), (5, 3)]  # t scales the direction


def test_segment_diagonal():
    # (0.5, 0.2) + t (1, 1), t <= 2.4: row crossings at t = .5, 1.5; column crossings at t = .8, 1.8
    assert cells(0.5, 0.2, 1, 1, 2.4, 10, 10) == [(0, 0), (1, 0), (1, 1), (2, 1), (2, 2)]
    # steeper one, negative column direction: (0.5, 5.5) + t (1, -0.5), t <= 4: columns cross at t = 1, 3
    assert cells(0.5, 5.5, 1, -0.5, 4.0, 10, 10) == [(0, 5), (1, 5), (1, 4), (2, 4), (3, 4), (3, 3), (4, 3)]


def test_segment_end_is_inclusive_of_the_end_cell():
    # the end point (2.0, 0.5) lies on the boundary into row 2: cell [2, 3) holds it
    assert cells(0.5, 0.5, 1, 0, 1.5, 5, 5) == [(0, 0), (1, 0), (2, 0)]
    assert cells(0.5, 0.5, 1, 0, 1.4, 5, 5) == [(0, 0), (1, 0)]


def test_segment_starting_outside_enters():
    # from (-3.5, 2.5) downwards: enters row 0 at t = 3.5
    assert cells(-3.5, 2.5, 1, 0, 6.0, 10, 10) == [(0, 2), (1, 2), (2, 2)]
    # from the left, diagonally: enters column 0 at t = 2 (row 3.2); rows cross at t = 2.8, 3.8,
    # columns at t = 3, 4; ends at (5.7, 2.5)
    assert cells(1.2, -2.0, 1, 1, 4.5, 10, 10) == [(3, 0), (4, 0), (4, 1), (5, 1), (5, 2)]
    # from beyond the far side, passing through and leaving
    assert cells(2.5, 12.5, 0, -1, 20.0, 4, 10) == [(2, j) for j in range(9, -1, -1)]


def test_segment_outside_gives_zero():
    assert cells(-3.5, 2.5, 1, 0, 2.0, 10, 10) == []      # stops short of the grid
    assert cells(-3.5, 2.5, -1, 0, 5.0, 10, 10) == []     # points away from it
    assert cells(12.5, 2.5, 0, 1, 5.0, 10, 10) == []      # parallel, beside it
    assert cells(-1.0, 11.0, 1, 1, 50.0, 10, 10) == []    # diagonal, missing the corner


def test_segment_count_fits_buffer():
    # the longest crossing of a grid: corner to corner, every row and column boundary crossed once
    got = cells(0.01, 0.02, 215, 50, 1.0, 215, 50)
    assert got[0] == (0, 0) and got[-1] == (214, 49) and len(got) == 215 + 50 - 1
    steps = np.diff(np.array(got), axis=0)
    assert ((np.abs(steps).sum(axis=1)) == 1).all()  # 4-connected, no cell skipped


# ---------------------------------------------------------------- raytrace

def test_empty_grid_all_free():
    out = raytrace(np.zeros((12, 9), np.uint8), (3.5, 4.5))
    assert out.dtype == np.uint8 and out.shape == (12, 9)
    assert (out == F).all()


@pytest.mark.parametrize("origin", [DEFAULT_GRID.origin_cell(), (0.0, 0.0), (215.0, 50.0), (0.0, 50.0), (107.3, 0.0)],
                         ids=["default", "corner00", "corner_far", "corner0c", "edge"])
def test_every_cell_reached_default_grid(origin):
    assert DEFAULT_GRID.origin_cell() == (0.0, 25.0)
    out = raytrace(np.zeros(DEFAULT_GRID.shape, np.uint8), origin)
    assert out.shape == (215, 50)
    assert (out == F).all(), np.argwhere(out != F)[:10]


def test_wall_across_all_columns():
    obs = np.zeros((20, 10), np.uint8)
    obs[8, :] = 1
    out = raytrace(obs, (0.5, 5.0))
    assert (out[:8] == F).all()
    assert (out[8] == O).all()
    assert (out[9:] == U).all()


def test_thick_wall():
    obs = np.zeros((20, 10), np.uint8)
    obs[8:10, :] = 1
    out = raytrace(obs, (0.5, 5.0))
    assert (out[:8] == F).all()
    assert (out[8:10] == O).all()
    assert (out[10:] == U).all()


def test_obstacle_behind_a_wall_is_unobserved():
    obs = np.zeros((20, 10), np.uint8)
    obs[8, :] = 1
    obs[14, 3] = 1
    obs[15:17, :] = 1
    out = raytrace(obs, (0.5, 5.0))
    assert (out[:8] == F).all() and (out[8] == O).all() and (out[9:] == U).all()


def test_single_pillar():
    obs = np.zeros((21, 21), np.uint8)
    obs[5, 10] = 1
    out = raytrace(obs, (0.5, 10.5))
    # The pillar [5,6)x[10,11) seen from (0.5, 10.5) blocks the rays with |dc/dr| < 0.5/4.5 = 1/9.
    assert out[5, 10] == O
    assert (out == O).sum() == 1
    assert (out[:5] == F).all()                      # in front of it: all free
    assert (out[6:, 10] == U).all()                  # straight behind: |dc/dr| <= 0.5/5.5 < 1/9
    assert (out[15:, 11] == U).all() and (out[15:, 9] == U).all()  # |dc/dr| <= 1.5/14.5 < 1/9
    assert out[5, 9] == F and out[5, 11] == F        # beside it
    assert out[6, 9] == F and out[6, 11] == F        # slopes 0.077..0.27: partly visible
    assert out[10, 11] == F and out[10, 9] == F      # slopes 0.048..0.158: partly visible
    assert (out[:, :9] == F).all() and (out[:, 12:] == F).all()  # columns >= 1.5 off axis: unshadowed
    # the shadow is symmetric about the ray axis (column j <-> 20 - j)
    assert np.array_equal(out, out[:, ::-1])
    # (14, 9) and (14, 11) reach slope 1/9 only at a corner: visible along a single grazing ray
    # (measure zero), so unobserved too. That is the whole shadow.
    expected_u = {(r, 10) for r in range(6, 21)} | {(r, c) for r in range(14, 21) for c in (9, 11)}
    got_u = {tuple(x) for x in np.argwhere(out == U).tolist()}
    assert got_u == expected_u
    # cells (r, 11) for r < 14 are partly visible: 1.5/(r-0.5) > 1/9
    assert all(out[r, 11] == F for r in range(0, 14))


def test_l_shape_enclosing_the_origin():
    obs = np.zeros((20, 20), np.uint8)
    obs[10, 0:11] = 1   # horizontal leg
    obs[0:11, 10] = 1   # vertical leg
    out = raytrace(obs, (0.5, 0.5))
    exp = np.full((20, 20), U, np.uint8)
    exp[:10, :10] = F
    exp[obs == 1] = O
    assert np.array_equal(out, exp)


def test_open_l_shape():
    obs = np.zeros((20, 20), np.uint8)
    obs[8, 4:12] = 1    # horizontal leg, rows ahead of the origin
    obs[8:14, 11] = 1   # vertical leg going away from the origin at the right end
    out = raytrace(obs, (0.5, 0.5))
    assert (out[obs == 1][:8] == O).all()               # the whole horizontal leg is seen
    assert out[8, 11] == O
    # ray from (0.5, 0.5) to any point of cell (9, 11) crosses row 8 at column 10.1..11.4 -> obstacle run
    assert out[9, 11] == O
    # the leg [8,9) x [4,12) blocks rays whose column at r = 9 is >= 4: slope dc/dr >= 3.5/8.5.
    # Cell (r, 8) has least slope 7.5/(r + 0.5): fully shadowed for r <= 17; (19, 8) is visible
    # over a wide angle. ((18, 8) is visible only through a 0.005 rad sliver, finer than the ray
    # spacing, so it is left out.)
    assert (out[9:18, 8] == U).all() and out[19, 8] == F
    assert out[15, 10] == U            # slopes 0.61..0.72: column 5.1..5.9 at row 8
    # the vertical leg below (9, 11) is seen only where a ray runs on inside obstacle cells;
    # rays reaching (10..13, 11) leave the leg sideways first: unobserved
    assert (out[10:14, 11] == U).all()
    assert out[9, 12] == U             # slopes 1.21..1.47: exits (8, 11) into free (8, 12) and stops
    # columns < 3 never meet the leg (at row 8..9 such a ray is left of column 2): free
    assert (out[:, :3] == F).all()
    # everything before row 8 is free
    assert (out[:8] == F).all()


def test_obstacle_in_origin_cell():
    obs = np.zeros((20, 20), np.uint8)
    obs[0, 10:12] = 1    # origin cell and its right neighbour: the run of the first obstacle
    obs[1, 10] = 1
    obs[2, 15] = 1       # a separate obstacle: never reached
    out = raytrace(obs, (0.5, 10.5))
    exp = np.full((20, 20), U, np.uint8)
    exp[0, 10] = exp[0, 11] = exp[1, 10] = O
    assert np.array_equal(out, exp)


def test_obstacle_in_origin_cell_alone():
    obs = np.zeros((7, 7), np.uint8)
    obs[3, 3] = 1
    out = raytrace(obs, (3.5, 3.5))
    exp = np.full((7, 7), U, np.uint8)
    exp[3, 3] = O
    assert np.array_equal(out, exp)


def test_origin_in_the_middle():
    obs = np.zeros((21, 21), np.uint8)
    out = raytrace(obs, (10.5, 10.5))
    assert (out == F).all()
    obs[5, :] = 1
    obs[15, :] = 1
    out = raytrace(obs, (10.5, 10.5))
    exp = np.full((21, 21), U, np.uint8)
    exp[6:15] = F
    exp[[5, 15]] = O
    assert np.array_equal(out, exp)
    # a box all round: inside free, the ring occupied, outside unobserved
    obs[:] = 0
    obs[4:17, 4] = obs[4:17, 16] = obs[4, 4:17] = obs[16, 4:17] = 1
    out = raytrace(obs, (10.5, 10.5))
    exp = np.full((21, 21), U, np.uint8)
    exp[5:16, 5:16] = F
    exp[obs == 1] = O
    assert np.array_equal(out, exp)


def test_raytrace_accepts_bool_and_noncontiguous():
    obs = np.zeros((20, 10), bool)
    obs[8, :] = True
    a = raytrace(obs, (0.5, 5.0))
    b = raytrace(np.asfortranarray(obs.astype(np.uint8) * 7), (0.5, 5.0))
    assert np.array_equal(a, b)


# ---------------------------------------------------------------- GridSpec

def test_default_grid_shape():
    g = DEFAULT_GRID
    assert (g.rows, g.cols, g.shape) == (215, 50, (215, 50))
    assert g.origin_cell() == (0.0, 25.0)
    assert g.params() == (0.0, -10.0, 0.4, 215, 50)


def test_to_cells_boundaries():
    g = DEFAULT_GRID
    xy = np.array([[0.0, 0.0], [85.999, 0.0], [86.0, 0.0], [-1e-9, 0.0],
                   [10.0, -10.0], [10.0, 9.999], [10.0, 10.0], [10.0, -10.001]])
    r, c, inside = g.to_cells(xy)
    assert r.tolist()[:2] == [0, 214] and r[2] == 215 and r[3] == -1
    assert c.tolist()[4:6] == [0, 49] and c[6] == 50 and c[7] == -1
    assert c[0] == 25
    assert inside.tolist() == [True, True, False, False, True, True, False, False]
    assert r.dtype == np.int64 and c.dtype == np.int64


def test_cell_centers():
    x, y = DEFAULT_GRID.cell_centers()
    assert x.shape == y.shape == (215, 50)
    assert x[0, 0] == pytest.approx(0.2) and x[-1, 0] == pytest.approx(85.8)
    assert y[0, 0] == pytest.approx(-9.8) and y[0, -1] == pytest.approx(9.8)
    r, c, inside = DEFAULT_GRID.to_cells(np.stack([x.ravel(), y.ravel()], 1))
    assert inside.all()
    assert np.array_equal(r.reshape(215, 50), np.broadcast_to(np.arange(215)[:, None], (215, 50)))
    assert np.array_equal(c.reshape(215, 50), np.broadcast_to(np.arange(50)[None, :], (215, 50)))


@pytest.mark.parametrize("kw", [dict(res=0.0), dict(res=-0.4), dict(x_max=0.0), dict(x_max=-1.0),
                                dict(y_max=-10.0), dict(x_max=86.1), dict(y_min=-10.2), dict(res=0.3)])
def test_bad_extents_raise(kw):
    with pytest.raises(ValueError):
        GridSpec(**kw)


def test_grid_dict_roundtrip():
    g = GridSpec(x_min=-4.0, x_max=40.0, y_min=-8.0, y_max=8.0, res=0.5)
    assert g.shape == (88, 32) and g.origin_cell() == (8.0, 16.0)
    assert GridSpec.from_dict(g.to_dict()) == g
