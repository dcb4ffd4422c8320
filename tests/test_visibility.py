"""labelgen.visibility: free evidence only along the line of sight up to the first return (analytic scenes)."""
import numpy as np
import pytest

from labelgen.grid import DEFAULT_GRID, FREE, GridSpec
from labelgen.raytrace import raytrace
from labelgen.visibility import ray_table, ray_tree, visibility

G = DEFAULT_GRID  # 215 x 50 cells of 0.4 m, the radar at (row 0, col 25)
ZERO = np.zeros(G.shape, np.float32)


def test_an_empty_grid_is_visible_everywhere():
    for blocker in ("soft", "hard"):
        v = visibility(np.zeros(G.shape, np.uint8), ZERO, G, blocker)
        assert v.dtype == np.float32 and (v == 1.0).all()
    # but no ray of it ends at a return: nothing is in front of one
    assert (visibility(np.zeros(G.shape, np.uint8), ZERO, G, "return") == 0.0).all()


def test_every_cell_is_on_a_ray_once_per_ray():
    starts, cells = ray_table(G.rows, G.cols, *G.origin_cell())
    assert np.array_equal(np.unique(cells), np.arange(G.rows * G.cols))
    for k in range(0, len(starts) - 1, 97):
        ray = cells[starts[k]:starts[k + 1]]
        assert len(np.unique(ray)) == len(ray)


@pytest.mark.parametrize("blocker", ["soft", "hard", "return", "max"])
def test_the_ray_tree_walks_each_ray_as_the_ray_table_lists_it(blocker):
    """The tree's visibility equals the module doc's rule walked ray by ray over ray_table (plain Python)."""
    g = GridSpec(x_min=0.0, x_max=12.0, y_min=-4.0, y_max=4.0, res=0.4)  # 30 x 20 cells
    rng = np.random.default_rng(3)
    clusters = (rng.random(g.shape) < 0.03).astype(np.uint8)
    p_occ = rng.choice(np.array([0.0, 0.1, 0.4, 0.8], np.float32), g.shape)
    starts, cells = ray_table(g.rows, g.cols, *g.origin_cell())
    node_cell, node_parent = ray_tree(g.rows, g.cols, *g.origin_cell())
    assert len(node_cell) < len(cells) and (node_parent < np.arange(len(node_parent))).all()
    want = np.zeros(g.rows * g.cols)
    for k in range(len(starts) - 1):
        t = 1.0
        ray = cells[starts[k]:starts[k + 1]]
        first = next((m for m, c in enumerate(ray) if clusters.flat[c]), None)
        if blocker == "return":  # OctoMap's end point: the cells in front of the ray's first return, if any
            want[ray[:0 if first is None else first]] = 1.0
            continue
        for c in ray:
            want[c] = max(want[c], t)
            p = float(p_occ.flat[c])
            if clusters.flat[c] or (blocker == "hard" and p > 0.5):
                break
            t = t * (1.0 - p) if blocker == "soft" else (min(t, 1.0 - p) if blocker == "max" else t)
    want[clusters.ravel() != 0] = 0.0
    got = visibility(clusters, p_occ, g, blocker, 0.5)
    assert np.array_equal(got.ravel(), want.astype(np.float32))


@pytest.mark.parametrize("blocker", ["soft", "hard"])
def test_a_cluster_wall_across_the_grid_hides_everything_behind_it(blocker):
    clusters = np.zeros(G.shape, np.uint8)
    clusters[100] = 1  # a wall of returns at x = 40.0-40.4 m, across the whole grid
    v = visibility(clusters, ZERO, G, blocker)
    assert (v[:100] == 1.0).all()  # in front: seen
    assert (v[100] == 0.0).all()  # the returns themselves: occupied evidence only (OctoMap)
    assert (v[101:] == 0.0).all()  # behind: nothing free


def test_an_occupied_wall_blocks_hard_above_the_threshold_only():
    p = ZERO.copy()
    p[50] = 0.6
    clusters = np.zeros(G.shape, np.uint8)
    v = visibility(clusters, p, G, "hard", threshold=0.5)
    assert (v[:51] == 1.0).all() and (v[51:] == 0.0).all()  # the wall's own cells are reached
    assert (visibility(clusters, p, G, "hard", threshold=0.6) == 1.0).all()  # p_occ must exceed it


def test_soft_wall_transmits_one_minus_p_occ():
    p = ZERO.copy()
    p[50] = 0.6
    v = visibility(np.zeros(G.shape, np.uint8), p, G, "soft")
    assert (v[:51] == 1.0).all()
    # straight ahead the ray crosses one wall cell: 1 - 0.6; elsewhere one or more, never more light
    assert np.allclose(v[51:, 25], 0.4, atol=1e-7)
    assert (v[51:] <= np.float32(0.4) + 1e-7).all() and (v[51:] > 0.0).all()


def test_soft_form_on_a_three_cell_ray_by_hand():
    g = GridSpec(x_min=0.0, x_max=1.2, y_min=-0.2, y_max=0.2, res=0.4)  # 3 x 1 cells, the radar at (0, 0.5)
    p = np.array([[0.5], [0.25], [0.9]], np.float32)
    v = visibility(np.zeros(g.shape, np.uint8), p, g, "soft")
    assert v[:, 0].tolist() == [1.0, 0.5, 0.375]  # 1; 1 - 0.5; (1 - 0.5) (1 - 0.25)
    clusters = np.array([[0], [1], [0]], np.uint8)
    assert visibility(clusters, p, g, "soft")[:, 0].tolist() == [1.0, 0.0, 0.0]  # a return: nothing behind
    assert visibility(np.zeros(g.shape, np.uint8), p, g, "hard", 0.4)[:, 0].tolist() == [1.0, 0.0, 0.0]
    assert visibility(np.zeros(g.shape, np.uint8), p, g, "hard", 0.5)[:, 0].tolist() == [1.0, 1.0, 1.0]


def test_max_form_on_a_three_cell_ray_by_hand():
    g = GridSpec(x_min=0.0, x_max=1.2, y_min=-0.2, y_max=0.2, res=0.4)  # 3 x 1 cells, the radar at (0, 0.5)
    p = np.array([[0.25], [0.5], [0.9]], np.float32)
    v = visibility(np.zeros(g.shape, np.uint8), p, g, "max")
    assert v[:, 0].tolist() == [1.0, 0.75, 0.5]  # 1; 1 - 0.25; 1 - max(0.25, 0.5)
    p2 = np.array([[0.5], [0.25], [0.9]], np.float32)  # a smaller p_occ behind a larger one lets no more through
    assert visibility(np.zeros(g.shape, np.uint8), p2, g, "max")[:, 0].tolist() == [1.0, 0.5, 0.5]
    clusters = np.array([[0], [1], [0]], np.uint8)
    assert visibility(clusters, p, g, "max")[:, 0].tolist() == [1.0, 0.0, 0.0]  # a return: nothing behind


def test_max_form_does_not_multiply_up_the_free_cells_residual_p_occ():
    # every cell at the K = 20 net's mean p_occ of lidar-free cells (module doc): straight ahead the
    # product of "soft" falls to 0.942^(x / 0.4 m) (0.003 at 40 m), "max" keeps 1 - 0.058 on the whole ray
    p = np.full(G.shape, 0.058, np.float32)
    clusters = np.zeros(G.shape, np.uint8)
    soft, mx = visibility(clusters, p, G, "soft"), visibility(clusters, p, G, "max")
    assert soft[100, 25] == pytest.approx((1 - 0.058) ** 100, rel=1e-4) and soft[100, 25] < 0.003
    assert mx[0, 25] == 1.0 and np.allclose(mx[1:, 25], 1 - 0.058) and (mx >= np.float32(1 - 0.058)).all()


def test_hard_clusters_alone_see_exactly_the_ray_trace_free_cells():
    rng = np.random.default_rng(3)
    clusters = (rng.random(G.shape) < 0.004).astype(np.uint8)
    v = visibility(clusters, ZERO, G, "hard")
    assert np.array_equal((v == 1.0) & (clusters == 0), raytrace(clusters, G.origin_cell()) == FREE)
    assert set(np.unique(v)) <= {0.0, 1.0}


def test_bad_arguments():
    with pytest.raises(ValueError, match="blocker"):
        visibility(np.zeros(G.shape, np.uint8), ZERO, G, "fuzzy")
    with pytest.raises(ValueError, match="expected the grid"):
        visibility(np.zeros((3, 3), np.uint8), ZERO, G)
