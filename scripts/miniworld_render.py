#!/usr/bin/env python3
"""Render the four egocentric camera views of every free node of an e2plan layout dataset.

    PYGLET_HEADLESS=true python3 scripts/miniworld_render.py LAYOUT.npz --out VIEWS.npz [--workers 2]
    PYGLET_HEADLESS=true python3 scripts/miniworld_render.py --self-test

Needs only `miniworld==2.1.0` (which brings numpy and pyglet). The script draws no random
number and computes no label: it turns the walls, nodes and objects of a layout file written
by `e2plan generate miniworld-grid|miniworld-graph|miniworld-semantic` into images, and
e2plan does everything else. The format of both files is in the repository's
docs/file-formats.md ("Views files").

Conventions (docs/visual.md): cell (row, col) is the room x in [col, col+1], z in [row, row+1];
a grid node is seen from its cell's centre, a graph node at p = (row, col) from x = col,
z = row; camera height 1.5, vertical field of view 60 degrees, pitch 0, 32x32 RGB. The views
are in the action order N, W, S, E (yaw_k = pi/2 + k pi/2), so turning the world by +90 degrees
moves what view k saw to view k+1. Wall cells have no geometry and are not rendered.
"""

from __future__ import annotations

import argparse
import io
import json
import math
import multiprocessing
import os
import sys
import tempfile
import zipfile

import numpy as np

FORMAT = "e2plan-views"
FORMAT_VERSION = 1
VIEW_ORDER = ["N", "W", "S", "E"]
IMAGE = 32
CAMERA = {"height": 1.5, "fov_y_degrees": 60.0, "pitch_degrees": 0.0, "forward_offset": 0.0}
SCENE = {
    "wall_texture": "brick_wall",
    "floor_texture": "floor_tiles_bw",
    "ceiling_texture": "concrete_tiles",
    "wall_height": 2.74,
    "room_gap": 0.0,
}
# Object categories of the semantic layouts: name -> (miniworld entity, its parameters).
CATEGORIES = {
    "red-pillar": ("Box", {"color": "red", "size": [0.5, 1.8, 0.5]}),
    "green-pillar": ("Box", {"color": "green", "size": [0.5, 1.8, 0.5]}),
    "blue-pillar": ("Box", {"color": "blue", "size": [0.5, 1.8, 0.5]}),
    "yellow-duckie": ("MeshEnt", {"mesh_name": "duckie", "height": 0.6}),
    "blue-ball": ("Ball", {"color": "blue", "size": 0.6}),
    "barrel": ("MeshEnt", {"mesh_name": "barrel", "height": 0.8}),
}
LAYOUT_WORLDS = ("miniworld-grid", "miniworld-graph", "miniworld-semantic")
# The fixed time stamp of every archive member, so the same layout gives the same bytes.
ZIP_TIME = (1980, 1, 1, 0, 0, 0)


class LayoutError(Exception):
    """A layout file that is not what the renderer expects: one line, no traceback."""


# ----------------------------------------------------------------------------- reading


def read_layout(path: str) -> dict:
    """The layout's metadata and, per split, what the renderer needs of each graph or maze."""
    try:
        archive = np.load(path, allow_pickle=False)
    except (OSError, ValueError, zipfile.BadZipFile) as e:
        raise LayoutError(f"{path}: expected an e2plan layout .npz, could not read it ({e})")
    with archive:
        names = set(archive.files)
        if "metadata" not in names:
            raise LayoutError(f"{path}: expected an array `metadata`, found none")
        try:
            meta = json.loads(archive["metadata"].tobytes())
        except ValueError as e:
            raise LayoutError(f"{path}: `metadata` is not JSON ({e})")
        layout = meta.get("layout") if isinstance(meta.get("layout"), dict) else {}
        world = layout.get("kind")
        if world not in LAYOUT_WORLDS:
            raise LayoutError(
                f"{path}: field `layout.kind` of `metadata`: expected one of {', '.join(LAYOUT_WORLDS)}, "
                f"found {world!r} (make layouts with `e2plan generate miniworld-…`)"
            )
        if not isinstance(layout.get("layout_id"), str):
            raise LayoutError(f"{path}: field `layout.layout_id` of `metadata`: expected a string")
        meta["layout_id"] = layout["layout_id"]
        splits = {}
        for split in ("train", "val", "test"):
            if f"{split}/maze" not in names:
                continue

            def get(name, dtype, ndim):
                key = f"{split}/{name}"
                if key not in names:
                    raise LayoutError(f"{path}: expected an array `{key}`, found none")
                a = archive[key]
                if a.dtype != np.dtype(dtype) or a.ndim != ndim:
                    raise LayoutError(
                        f"{path}: array `{key}`: expected {np.dtype(dtype)} with {ndim} "
                        f"dimensions, found {a.dtype} {a.shape}"
                    )
                return a

            maze = get("maze", "u1", 3)
            s = {"maze": maze}
            if world != "miniworld-grid":
                offsets = get("node_offsets", "i8", 1)
                positions = get("positions", "f4", 2)
                obstacle = get("obstacle", "u1", 1)
                if len(offsets) != len(maze) + 1 or offsets[0] != 0 or offsets[-1] != len(positions):
                    raise LayoutError(
                        f"{path}: array `{split}/node_offsets`: expected {len(maze) + 1} offsets "
                        f"from 0 to {len(positions)}, found {len(offsets)} ending at {offsets[-1]}"
                    )
                s.update(offsets=offsets, positions=positions, obstacle=obstacle)
            if world == "miniworld-semantic":
                s["object_offsets"] = get("object_offsets", "i8", 1)
                s["object_category"] = get("object_category", "i4", 1)
                s["object_positions"] = get("object_positions", "f4", 2)
            splits[split] = s
        if world == "miniworld-semantic":
            categories = (meta.get("generator") or {}).get("categories")
            if not isinstance(categories, list) or any(c not in CATEGORIES for c in categories):
                raise LayoutError(
                    f"{path}: field `generator.categories` of `metadata`: expected a list of "
                    f"{', '.join(CATEGORIES)}, found {categories!r}"
                )
    if not splits:
        raise LayoutError(f"{path}: expected at least one split (`train/maze`, …), found none")
    return {"meta": meta, "world": world, "splits": splits}


def tasks(layout: dict):
    """One unit of work per maze or graph, in file order: (split, index, what to render)."""
    world = layout["world"]
    categories = (layout["meta"].get("generator") or {}).get("categories", [])
    for split, s in layout["splits"].items():
        for g, maze in enumerate(s["maze"]):
            if world == "miniworld-grid":
                rows, cols = np.nonzero(maze == 0)
                cameras = np.stack([rows + 0.5, cols + 0.5], axis=1)
            else:
                a, b = s["offsets"][g], s["offsets"][g + 1]
                free = s["obstacle"][a:b] == 0
                cameras = s["positions"][a:b][free].astype(np.float64)
            objects = []
            if world == "miniworld-semantic":
                a, b = s["object_offsets"][g], s["object_offsets"][g + 1]
                for c, p in zip(s["object_category"][a:b], s["object_positions"][a:b]):
                    objects.append((categories[int(c)], float(p[0]), float(p[1])))
            yield split, g, {"maze": maze, "cameras": cameras, "objects": objects}


# ----------------------------------------------------------------------------- rendering

_ENV = None


def _make_env():
    """The Miniworld environment of this process (one GL context, textures loaded once)."""
    from miniworld.entity import Ball, Box, MeshEnt
    from miniworld.miniworld import MiniWorldEnv

    entities = {"Box": Box, "Ball": Ball, "MeshEnt": MeshEnt}

    class MazeWorld(MiniWorldEnv):
        def __init__(self):
            self.scene = {"maze": np.zeros((1, 1), np.uint8), "objects": []}
            super().__init__(
                max_episode_steps=1,
                obs_width=IMAGE,
                obs_height=IMAGE,
                window_width=IMAGE,
                window_height=IMAGE,
                domain_rand=False,
            )

        def _gen_world(self):
            maze = self.scene["maze"]
            m_rows, m_cols = maze.shape
            rooms = {}
            for r in range(m_rows):
                for c in range(m_cols):
                    if maze[r, c] == 0:
                        rooms[r, c] = self.add_rect_room(
                            min_x=c,
                            max_x=c + 1,
                            min_z=r,
                            max_z=r + 1,
                            wall_tex=SCENE["wall_texture"],
                            floor_tex=SCENE["floor_texture"],
                            ceil_tex=SCENE["ceiling_texture"],
                            wall_height=SCENE["wall_height"],
                        )
            for (r, c), room in rooms.items():
                if (r, c + 1) in rooms:
                    self.connect_rooms(room, rooms[r, c + 1], min_z=r, max_z=r + 1)
                if (r + 1, c) in rooms:
                    self.connect_rooms(room, rooms[r + 1, c], min_x=c, max_x=c + 1)
            for name, row, col in self.scene["objects"]:
                kind, params = CATEGORIES[name]
                self.place_entity(entities[kind](**params), pos=[col, 0.0, row], dir=0.0)
            if not rooms:
                self.add_rect_room(min_x=0, max_x=1, min_z=0, max_z=1)
            self.place_agent(pos=[0.5, 0.0, 0.5], dir=0.0)

    return MazeWorld()


def _env():
    global _ENV
    if _ENV is None:
        # Miniworld prints "Falling back to num_samples=4" where the driver has fewer
        # multisamples than it asks for; the count is recorded in the metadata instead.
        import contextlib

        with contextlib.redirect_stdout(io.StringIO()):
            _ENV = _make_env()
    return _ENV


def render(scene: dict, depth: bool = False) -> np.ndarray:
    """Views `(cameras, 4, 32, 32, 3)` u8 (or centre-pixel depths `(cameras, 4)` f32)."""
    env = _env()
    env.scene = {"maze": np.asarray(scene["maze"]), "objects": scene["objects"]}
    env.reset()
    cameras = scene["cameras"]
    if depth:
        out = np.zeros((len(cameras), 4), np.float32)
    else:
        out = np.zeros((len(cameras), 4, IMAGE, IMAGE, 3), np.uint8)
    for i, (row, col) in enumerate(cameras):
        for k in range(4):
            env.agent.pos = np.array([col, 0.0, row])
            env.agent.dir = math.pi / 2 + k * math.pi / 2
            if depth:
                out[i, k] = env.render_depth()[IMAGE // 2, IMAGE // 2, 0]
            else:
                out[i, k] = env.render_obs()
    return out


def _render_task(task):
    split, g, scene = task
    return split, g, render(scene)


def renderer_facts() -> dict:
    """The GL renderer and the frame buffer's sample count, recorded with the data."""
    from pyglet.gl import GL_SAMPLES, GLint, gl_info, glGetIntegerv

    env = _env()
    env.obs_fb.bind()
    samples = GLint(0)
    glGetIntegerv(GL_SAMPLES, samples)
    import miniworld
    import pyglet

    return {
        "miniworld": miniworld.__version__,
        "pyglet": pyglet.version,
        "numpy": np.__version__,
        "gl_renderer": gl_info.get_renderer(),
        "gl_version": str(gl_info.get_version()),
        "msaa_samples": int(samples.value),
        "headless": os.environ.get("PYGLET_HEADLESS", "") not in ("", "0", "false"),
    }


# ----------------------------------------------------------------------------- writing


def _write_array(zf: zipfile.ZipFile, name: str, array: np.ndarray) -> None:
    info = zipfile.ZipInfo(name + ".npy", date_time=ZIP_TIME)
    info.compress_type = zipfile.ZIP_DEFLATED
    with zf.open(info, "w", force_zip64=True) as f:
        np.lib.format.write_array(f, np.ascontiguousarray(array), allow_pickle=False)


def write_views(layout: dict, out: str, workers: int, progress) -> dict:
    """Render every task and write the views file atomically (temporary file, then rename)."""
    facts = renderer_facts()
    meta = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "layout_id": layout["meta"]["layout_id"],
        "layout_world": layout["world"],
        "view_order": VIEW_ORDER,
        "view_yaw": "yaw_k = pi/2 + k*pi/2 (heading (cos yaw, 0, -sin yaw); x = col, z = row)",
        "rotation_rule": "a +90 degree turn of the world, (row, col) -> (-col, row), moves view k to k+1 mod 4",
        "image": {"height": IMAGE, "width": IMAGE, "channels": 3, "layout": "HWC", "color": "RGB", "dtype": "u8"},
        "camera": CAMERA,
        "scene": SCENE,
        "categories": {c: {"entity": k, **p} for c, (k, p) in CATEGORIES.items()}
        if layout["world"] == "miniworld-semantic"
        else {},
        "renderer": facts,
    }
    all_tasks = list(tasks(layout))
    directory = os.path.dirname(os.path.abspath(out))
    fd, tmp = tempfile.mkstemp(prefix=".views-", suffix=".tmp", dir=directory)
    os.close(fd)
    try:
        with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED, allowZip64=True) as zf:
            _write_array(zf, "metadata", np.frombuffer(json.dumps(meta, sort_keys=True).encode(), np.uint8))
            for split, s in layout["splits"].items():
                _write_array(zf, f"{split}/view_index", view_index(layout["world"], s))
            if workers > 1:
                ctx = multiprocessing.get_context("spawn")
                with ctx.Pool(workers) as pool:
                    results = pool.imap(_render_task, all_tasks, chunksize=1)
                    for done, (split, g, views) in enumerate(results, 1):
                        _write_array(zf, f"{split}/views/{g:06}", views)
                        progress(done, len(all_tasks), len(views))
            else:
                for done, task in enumerate(all_tasks, 1):
                    split, g, views = _render_task(task)
                    _write_array(zf, f"{split}/views/{g:06}", views)
                    progress(done, len(all_tasks), len(views))
        os.replace(tmp, out)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise
    return meta


def view_index(world: str, s: dict) -> np.ndarray:
    """Each node's row in its graph's block of views, −1 where nothing is rendered."""
    if world == "miniworld-grid":
        free = s["maze"] == 0
        index = np.full(s["maze"].shape, -1, np.int32)
        for g in range(len(free)):
            index[g][free[g]] = np.arange(int(free[g].sum()), dtype=np.int32)
        return index
    index = np.full(len(s["obstacle"]), -1, np.int32)
    offsets = s["offsets"]
    for g in range(len(offsets) - 1):
        a, b = offsets[g], offsets[g + 1]
        free = s["obstacle"][a:b] == 0
        index[a:b][free] = np.arange(int(free.sum()), dtype=np.int32)
    return index


# ----------------------------------------------------------------------------- self-test

SELF_TEST_MAZE = np.array(
    [
        [1, 1, 1, 1, 1, 1, 1],
        [1, 0, 0, 0, 1, 0, 1],
        [1, 0, 1, 0, 1, 0, 1],
        [1, 0, 1, 0, 0, 0, 1],
        [1, 0, 0, 0, 1, 0, 1],
        [1, 1, 0, 1, 1, 0, 1],
        [1, 1, 1, 1, 1, 1, 1],
    ],
    np.uint8,
)
STEPS = [(-1, 0), (0, -1), (1, 0), (0, 1)]  # N, W, S, E in (d row, d col)


def self_test() -> int:
    """Every free cell of a 7x7 maze, every view: the centre pixel's depth is the distance to
    the first wall ahead (0.5 + the free cells in that direction), within 0.05."""
    maze = SELF_TEST_MAZE
    rows, cols = np.nonzero(maze == 0)
    scene = {"maze": maze, "cameras": np.stack([rows + 0.5, cols + 0.5], axis=1), "objects": []}
    depth = render(scene, depth=True)
    mismatches = 0
    for i, (r, c) in enumerate(zip(rows, cols)):
        for k, (dr, dc) in enumerate(STEPS):
            ahead, rr, cc = 0, r + dr, c + dc
            while maze[rr, cc] == 0:
                ahead, rr, cc = ahead + 1, rr + dr, cc + dc
            want = 0.5 + ahead
            if abs(float(depth[i, k]) - want) > 0.05:
                mismatches += 1
                print(f"cell ({r}, {c}) view {VIEW_ORDER[k]}: depth {depth[i, k]:.3f}, expected {want}")
    views = render(scene)
    facts = renderer_facts()
    print(
        f"self-test: {len(rows)} free cells x 4 views, {mismatches} depth mismatches; "
        f"views {views.shape} {views.dtype}, renderer {facts['gl_renderer']}, "
        f"{facts['msaa_samples']} MSAA samples, miniworld {facts['miniworld']}"
    )
    return 0 if mismatches == 0 else 1


# ----------------------------------------------------------------------------- main


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("layout", nargs="?", help="a layout file from `e2plan generate miniworld-…`")
    parser.add_argument("--out", help="the views file to write")
    parser.add_argument("--workers", type=int, default=1, help="rendering processes (default 1)")
    parser.add_argument("--self-test", action="store_true", help="check depths on a 7x7 maze and exit")
    args = parser.parse_args(argv)
    try:
        if args.self_test:
            return self_test()
        if not args.layout or not args.out:
            raise LayoutError("expected LAYOUT.npz and --out VIEWS.npz (or --self-test)")
        if args.workers < 1:
            raise LayoutError(f"--workers: expected at least 1, found {args.workers}")
        if os.path.abspath(args.out) == os.path.abspath(args.layout):
            raise LayoutError(f"--out: expected a file other than the layout, found {args.out}")
        layout = read_layout(args.layout)
        import time

        start = time.monotonic()
        rendered = [0]

        def progress(done, total, nodes):
            rendered[0] += nodes
            if done == total or done % 10 == 0:
                rate = 4 * rendered[0] / max(time.monotonic() - start, 1e-9)
                print(f"rendered {done}/{total} graphs, {rendered[0]} nodes, {rate:.0f} views/s", file=sys.stderr)

        write_views(layout, args.out, args.workers, progress)
        seconds = time.monotonic() - start
        print(f"wrote {args.out}: {rendered[0]} nodes x 4 views in {seconds:.1f} s ({4 * rendered[0] / seconds:.0f} views/s)")
        return 0
    except LayoutError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
