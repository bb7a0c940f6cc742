#!/usr/bin/env python3
"""Route planning: terrasense (A* and Dijkstra) against scikit-image's MCP_Geometric.

Both plan on the same class raster, with the same per-class costs and the same end cells, and
must agree on the optimal cost within 1e-6 relative. MCP_Geometric's rule is the contract's:
a move costs its length times the mean of the two cells' costs, the start cell's own cost is
not counted, and infinite costs are impassable (checked on a small case below).

Runs alternate (terrasense, skimage, terrasense, ...) with one thread each; medians are
reported. Needs `pip install scikit-image` in the venv and `cargo build --release`.

    OMP_NUM_THREADS=1 .venv/bin/python scripts/bench_planning.py --size 2000 --runs 5
"""

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
from scipy import ndimage  # noqa: E402
from skimage.graph import MCP_Geometric  # noqa: E402

# Class costs: 0 asphalt, 1 grass, 2 cobblestone, 3 parking_lot, 4 gravel; 255 (buildings,
# unknown) impassable.
COSTS = {"0": 1.0, "1": 3.0, "2": 2.0, "3": 1.5, "4": 2.5, "unknown": None}


def make_world(size, seed):
    """A campus-like class raster: smooth random regions of the five classes and buildings."""
    rng = np.random.default_rng(seed)
    sigma = size / 40.0
    fields = [ndimage.gaussian_filter(rng.standard_normal((size, size)), sigma) for _ in range(5)]
    classes = np.argmax(np.stack(fields), axis=0).astype(np.uint8)
    buildings = ndimage.gaussian_filter(rng.standard_normal((size, size)), sigma / 2)
    classes[buildings > np.quantile(buildings, 0.93)] = 255
    return classes


def crop_world(path, size):
    from PIL import Image

    world = np.asarray(Image.open(path))
    if world.ndim != 2 or min(world.shape) < size:
        sys.exit(f"{path}: need an 8-bit grey raster of at least {size} x {size}")
    top, left = (world.shape[0] - size) // 2, (world.shape[1] - size) // 2
    return np.ascontiguousarray(world[top:top + size, left:left + size])


def cost_array(classes):
    lookup = np.full(256, 1.0)
    for key, cost in COSTS.items():
        index = 255 if key == "unknown" else int(key)
        lookup[index] = np.inf if cost is None else cost
    return lookup[classes]


def end_cells(classes):
    """Passable cells near two opposite corners."""
    size = classes.shape[0]
    passable = np.argwhere(classes != 255)
    start = passable[np.argmin(np.abs(passable - [size // 20, size // 20]).sum(axis=1))]
    goal = passable[np.argmin(np.abs(passable - [size - size // 20, size - size // 20]).sum(axis=1))]
    return tuple(int(v) for v in start), tuple(int(v) for v in goal)


def centre(cell, size, resolution):
    row, col = cell
    return (col + 0.5) * resolution, (size - row - 0.5) * resolution


def check_mcp_rule():
    # Wall with a gap: 1 + sqrt2 + sqrt2 + 1 through the gap, start cost not counted.
    c = np.array([[1, np.inf, 1], [1, np.inf, 1], [1, 1, 1.0]])
    cum, _ = MCP_Geometric(c).find_costs([(0, 0)], [(0, 2)])
    assert abs(cum[0, 2] - (2 + 2 * np.sqrt(2))) < 1e-12, cum


def run_skimage(costs, start, goal, resolution):
    started = time.perf_counter()
    mcp = MCP_Geometric(costs, fully_connected=True, sampling=(resolution, resolution))
    cumulative, _ = mcp.find_costs([start], [goal])
    path = mcp.traceback(goal)
    seconds = time.perf_counter() - started
    return {"cost": float(cumulative[goal]), "path_cells": len(path), "seconds": seconds}


def run_terrasense(binary, grid_file, size, resolution, start, goal, algorithm):
    sx, sy = centre(start, size, resolution)
    gx, gy = centre(goal, size, resolution)
    out = subprocess.run(
        [binary, "bench", "planning", "--grid", grid_file, "--size", str(size),
         "--resolution", str(resolution), "--costs", json.dumps(COSTS),
         "--start", f"{sx},{sy}", "--goal", f"{gx},{gy}", "--algorithm", algorithm],
        check=True, capture_output=True, text=True,
    )
    return json.loads(out.stdout)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=2000)
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--resolution", type=float, default=0.05)
    parser.add_argument("--seed", type=int, default=3)
    parser.add_argument("--binary", default="target/release/terrasense")
    parser.add_argument("--world", help="a simulated gt/world.png to crop (centre) instead of "
                        "the synthetic raster")
    args = parser.parse_args()

    check_mcp_rule()
    classes = make_world(args.size, args.seed) if args.world is None else crop_world(args.world, args.size)
    costs = cost_array(classes)
    start, goal = end_cells(classes)
    times = {"astar": [], "dijkstra": [], "skimage": []}
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        grid_file = os.path.join(tmp, "classes.u8")
        classes.tofile(grid_file)
        for _ in range(args.runs):
            for name in ("astar", "skimage", "dijkstra", "skimage"):
                if name == "skimage":
                    result = run_skimage(costs, start, goal, args.resolution)
                else:
                    result = run_terrasense(args.binary, grid_file, args.size, args.resolution,
                                            start, goal, name)
                times[name].append(result["seconds"])
                results[name] = result
    reference = results["skimage"]["cost"]
    for name in ("astar", "dijkstra"):
        rel = abs(results[name]["cost"] - reference) / reference
        if rel > 1e-6:
            sys.exit(f"{name} cost {results[name]['cost']} differs from skimage {reference} ({rel:.2e})")
    medians = {name: statistics.median(t) for name, t in times.items()}
    source = args.world or f"synthetic seed {args.seed}"
    print(f"{source}: grid {args.size} x {args.size} at {args.resolution} m, start {start}, goal {goal}, "
          f"{args.runs} alternating runs each, 1 thread")
    print(f"optimal cost: skimage {reference:.9f}, A* {results['astar']['cost']:.9f}, "
          f"Dijkstra {results['dijkstra']['cost']:.9f}")
    print(f"cells expanded: A* {results['astar']['expanded']}, "
          f"Dijkstra {results['dijkstra']['expanded']}")
    for name in ("skimage", "astar", "dijkstra"):
        t = times[name]
        print(f"{name:9s} median {medians[name]:.3f} s  (runs: {', '.join(f'{x:.3f}' for x in t)})")
    for name in ("astar", "dijkstra"):
        print(f"speed-up of {name} over skimage MCP_Geometric: {medians['skimage'] / medians[name]:.2f}x")


if __name__ == "__main__":
    main()
