#!/usr/bin/env python3
"""Cross-check e2plan's dataset files with plain numpy (no e2plan code involved).

Usage: python3 scripts/numpy_crosscheck.py GRAPH.npz GRID.npz OUT_GPPN.npz

1. Opens a Graph World and a Grid World dataset with np.load, reads the metadata JSON, checks
   every documented array's dtype and shape, the CSR offsets, that labels equal
   positions[next] - positions[i], and that grid labels step to the neighbour one closer.
2. Writes the Grid World test mazes as a legacy GPPN 9-array file with np.savez (float64,
   1 = free, one-hot policy in N, E, W, S order), for `e2plan import gppn` to read back.
"""
import json
import sys

import numpy as np


def check_graph(path):
    f = np.load(path)
    meta = json.loads(f["metadata"].tobytes())
    assert meta["format"] == "e2plan-dataset" and meta["world"] == "graph-world", meta
    for s in ["train", "val", "test"]:
        no, eo = f[f"{s}/node_offsets"], f[f"{s}/edge_offsets"]
        pos, edges = f[f"{s}/positions"], f[f"{s}/edges"]
        nxt, lab = f[f"{s}/next"], f[f"{s}/labels"]
        assert no.dtype == np.int64 and pos.dtype == np.float32 and edges.dtype == np.uint32
        assert len(no) == meta["splits"][s] + 1 and no[-1] == len(pos) and eo[-1] == len(edges)
        for g in range(len(no) - 1):
            a, b = no[g], no[g + 1]
            p, n, l = pos[a:b], nxt[a:b], lab[a:b]
            e = edges[eo[g]:eo[g + 1]]
            assert e.max() < b - a
            has = n >= 0
            np.testing.assert_array_equal(l[has], p[n[has]] - p[has])
            assert np.isnan(l[~has]).all()
            es = set(map(tuple, e.tolist()))
            assert all((i, int(j)) in es for i, j in zip(np.nonzero(has)[0], n[has]))
    print(f"{path}: graph-world arrays consistent ({meta['splits']})")


def check_grid_and_export(path, out):
    f = np.load(path)
    meta = json.loads(f["metadata"].tobytes())
    assert meta["world"] == "grid-world" and meta["action_order"] == "4abs-cc"
    m = meta["grid_size"]
    cc = np.array([[-1, 0], [0, -1], [1, 0], [0, 1]])  # N W S E
    arrays = []
    for s in ["train", "val", "test"]:
        maze, goal, values, labels = (f[f"{s}/{k}"] for k in ["maze", "goal", "values", "labels"])
        assert maze.shape[1:] == (m, m) and labels.dtype == np.int8
        for k in range(len(maze)):
            r, c = np.nonzero(labels[k] >= 0)
            d = cc[labels[k][r, c]]
            nr, nc = r + d[:, 0], c + d[:, 1]
            assert (maze[k][nr, nc] == 0).all()
            np.testing.assert_array_equal(values[k][nr, nc], values[k][r, c] + 1)
        n = len(maze)
        goal_map = np.zeros((n, 1, m, m))
        goal_map[np.arange(n), 0, goal[:, 0], goal[:, 1]] = 1.0
        policy = np.zeros((n, 4, 1, m, m))
        news_of_cc = np.array([0, 2, 3, 1])  # cc index -> news index
        kk, rr, cc_ = np.nonzero(labels >= 0)
        policy[kk, news_of_cc[labels[kk, rr, cc_]], 0, rr, cc_] = 1.0
        arrays += [(1 - maze).astype(np.float64), goal_map, policy]
    np.savez(out, *arrays)
    print(f"{path}: grid-world labels are shortest-path moves; wrote GPPN 9-array file {out}")


if __name__ == "__main__":
    check_graph(sys.argv[1])
    check_grid_and_export(sys.argv[2], sys.argv[3])
