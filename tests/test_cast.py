"""The synthetic sensors' ray caster against brute force: every ray's hit is the nearest of all
boxes and the ground, ties going to the ground, then to the lowest box index."""
import math

import numba as nb
import numpy as np

from labelgen.synth.cast import FACE_GROUND, GROUND, MISS, ray_box, cast_rays


@nb.njit
def _brute(origin, dirs, max_range, boxes, ground):
    m = dirs.shape[0]
    t_out, hit, face = np.empty(m), np.empty(m, np.int64), np.empty(m, np.int64)
    for j in range(m):
        best, bi, bf = max_range[j], MISS, -1
        if ground and dirs[j, 2] < -1e-9 and -origin[2] / dirs[j, 2] < best:
            best, bi, bf = -origin[2] / dirs[j, 2], GROUND, FACE_GROUND
        for i in range(boxes.shape[0]):  # every box, in index order: the first of equal hits stays
            t, f = ray_box(origin[0], origin[1], origin[2], dirs[j, 0], dirs[j, 1], dirs[j, 2], boxes[i, 0],
                            boxes[i, 1], boxes[i, 2], boxes[i, 3], boxes[i, 4], boxes[i, 5], boxes[i, 6], boxes[i, 7])
            if t < best:
                best, bi, bf = t, i, f
        t_out[j], hit[j], face[j] = best, bi, bf
    return t_out, hit, face


def _boxes(rng, n):
    yaw = rng.uniform(-math.pi, math.pi, n)
    b = np.stack([rng.uniform(-40, 40, n), rng.uniform(-40, 40, n), np.zeros(n), rng.uniform(0.2, 4.0, n),
                  rng.uniform(0.2, 6.0, n), rng.uniform(0.2, 2.0, n), np.cos(yaw), np.sin(yaw)], 1)
    b[n // 2:n // 2 + 5] = b[:5]  # duplicates: exact ties between boxes
    b[-1, :2], b[-1, 4:6] = (0.0, 30.0), (100.0, 0.5)  # a long wall whose bounding circle holds the origin
    return np.ascontiguousarray(b)


def test_cast_rays_equals_brute_force():
    rng = np.random.default_rng(7)
    hits = set()
    for trial in range(6):
        boxes = _boxes(rng, 300)
        origin = np.array([rng.uniform(-5, 5), rng.uniform(-5, 5), rng.uniform(0.3, 2.0)])
        d = rng.normal(size=(4000, 3))
        d[:, 2] = np.abs(d[:, 2]) * np.sign(rng.uniform(-1, 0.3, len(d)))  # mostly downward, as lidar rays
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        max_range = rng.uniform(5.0, 80.0, len(d))
        for ground, nbins in ((True, 1080), (False, 720), (True, 7)):
            got = cast_rays(origin, d, max_range, boxes, ground, nbins)
            want = _brute(origin, d, max_range, boxes, ground)
            for g, w in zip(got, want):
                assert np.array_equal(g, w)
            hits |= set(np.unique(got[1]).tolist())
    # duplicated boxes were hit, always through the lower index; ground, misses and the wall too
    assert hits & set(range(5)) and not hits & set(range(150, 155)) and {GROUND, MISS, 299} <= hits


def test_equal_hits_go_to_the_lower_index_whatever_the_distance_order():
    # two boxes whose fronts share the plane x = 10; the higher-index one reaches nearer elsewhere
    boxes = np.array([[10.5, 0.0, 0.0, 2.0, 0.5, 0.5, 1.0, 0.0],
                      [12.0, 0.0, 0.0, 2.0, 2.0, 3.0, 1.0, 0.0]])
    d = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    t, hit, face = cast_rays(np.array([0.0, 0.2, 1.0]), d, np.array([50.0, 50.0]), boxes, True, 360)
    assert t[0] == 10.0 and hit[0] == 0 and face[0] == 0 and hit[1] == MISS
    t, hit, _ = cast_rays(np.array([0.0, 0.2, 1.0]), d, np.array([50.0, 50.0]), boxes[::-1].copy(), True, 360)
    assert t[0] == 10.0 and hit[0] == 0  # reversed: now the big box has index 0
