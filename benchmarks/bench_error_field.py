"""How fast is floorcal's error field, beside the plain ways of computing it?

The paper's worked example (its 176 x 144 frame, 177 x 145 pixels) and the same floor
quadrilateral seen by a 1920 x 1080 frame (1921 x 1081 pixels), 1 cm errors, all 256
sign vectors:

- exact: ``floorcal.error_field`` against (a) solving each of the 256 maps and mapping
  every pixel with ``ProjectiveMap.to_floor`` in float64, running max (the convention the
  tests check against), and (b) the same with ``cv2.perspectiveTransform`` (SIMD C++) per
  map;
- linear: ``error_field(method="linear")`` (the L1 closed form) against enumerating the
  paper's first-order variations of the 256 vectors (small frame only: on the large one
  it needs 256 x 2 M x 2 floats at once).

The machine is shared with other work, so every timing is the median of several runs
(floorcal: 5, peers: 3 on the small frame, 1 on the large one), and the numbers are noisy;
the load average at the start and end is recorded with them.
floorcal runs on one core (see bounds._BLOCK_PIXELS for why); its CPU time is recorded
beside the wall time. Peak memory is numpy's traced allocation during one run
(tracemalloc).

Run from the repository root: python benchmarks/bench_error_field.py
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import time
import tracemalloc
from pathlib import Path

import cv2
import numpy as np

import floorcal
from floorcal import ProjectiveMap, closed_form, error_field, exact_map, first_order_variations, sign_vectors
from floorcal.fields import frame_grid

QUAD = floorcal.worked_example().quad
FRAMES = {"worked example 176x144": (176, 144), "1920x1080": (1920, 1080)}
DELTA = 1.0


def timed(function, repeats: int, cpu: list | None = None):
    """Median wall time of `repeats` calls (and, into `cpu`, the median CPU time)."""
    times, cpu_times, result = [], [], None
    for _ in range(repeats):
        start, start_cpu = time.perf_counter(), time.process_time()
        result = function()
        times.append(time.perf_counter() - start)
        cpu_times.append(time.process_time() - start_cpu)
    if cpu is not None:
        cpu.append(statistics.median(cpu_times))
    return statistics.median(times), result


def peak_memory(function) -> float:
    """Peak numpy allocation of one call, MB."""
    tracemalloc.start()
    function()
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return peak / 1e6


def perturbed_maps(frame):
    quads = QUAD[None] + DELTA * sign_vectors().reshape(256, 4, 2)
    return [ProjectiveMap.from_vector(c) for c in closed_form(quads, frame).coefficients]


def exact_numpy(frame):
    grid = frame_grid(frame)
    nominal = exact_map(QUAD, frame=frame).to_floor(grid)
    largest = np.zeros(grid.shape)
    for H in perturbed_maps(frame):
        np.maximum(largest, np.abs(H.to_floor(grid) - nominal), out=largest)
    return largest


def exact_opencv(frame):
    grid = frame_grid(frame)
    points = grid.reshape(-1, 1, 2)
    nominal = cv2.perspectiveTransform(points, exact_map(QUAD, frame=frame).inverse().as_matrix())
    largest = np.zeros_like(nominal)
    for H in perturbed_maps(frame):
        floor = cv2.perspectiveTransform(points, H.inverse().as_matrix())
        np.maximum(largest, np.abs(floor - nominal), out=largest)
    return largest.reshape(grid.shape)


def linear_enumeration(frame):
    grid = frame_grid(frame)
    v = first_order_variations(QUAD, frame, DELTA * sign_vectors(), pixels=grid)
    return np.abs(v.dfloor).max(axis=0)


def main() -> None:
    rows, results = [], {"settings": {"delta_cm": DELTA, "sign_vectors": 256, "cpu_count": os.cpu_count(),
                                      "machine": platform.processor() or platform.machine(),
                                      "numpy": np.__version__, "opencv": cv2.__version__,
                                      "load_average_at_start": os.getloadavg()}, "runs": []}
    for name, frame in FRAMES.items():
        pixels = (frame[0] + 1) * (frame[1] + 1)
        big = pixels > 1e6
        peer_repeats = 1 if big else 3
        for method in ("exact", "linear"):
            cpu = []
            seconds, field = timed(lambda: error_field(QUAD, frame, delta=DELTA, method=method), 5, cpu)
            memory = peak_memory(lambda: error_field(QUAD, frame, delta=DELTA, method=method))
            entry = {"frame": name, "pixels": pixels, "method": method, "floorcal_s": seconds,
                     "floorcal_cpu_s": cpu[0],
                     "floorcal_peak_MB": memory, "max_error_x_cm": field.max_error("x"),
                     "max_error_y_cm": field.max_error("y"), "peers": {}}
            peers = {"exact": {"numpy float64, map by map": exact_numpy, "cv2.perspectiveTransform, map by map": exact_opencv},
                     "linear": {} if big else {"enumerate 256 first-order variations": linear_enumeration}}[method]
            for peer, function in peers.items():
                peer_seconds, largest = timed(lambda: function(frame), peer_repeats)
                agree = max(float(np.abs(largest[..., 0] - field.max_dx).max() / field.max_error("x")),
                            float(np.abs(largest[..., 1] - field.max_dy).max() / field.max_error("y")))
                entry["peers"][peer] = {"seconds": peer_seconds, "ratio": peer_seconds / seconds,
                                        "max_relative_difference": agree}
                rows.append((name, method, peer, peer_seconds, seconds, peer_seconds / seconds, agree))
            if not peers:
                rows.append((name, method, "-", float("nan"), seconds, float("nan"), float("nan")))
            results["runs"].append(entry)
            print(f"{name:24s} {method:6s} floorcal {seconds:7.3f} s (CPU {cpu[0]:6.3f} s)  peak {memory:6.0f} MB  "
                  f"max |dx| {field.max_error('x'):.4f} cm, |dy| {field.max_error('y'):.4f} cm", flush=True)
    print()
    print(f"{'frame':24s} {'method':6s} {'peer':40s} {'peer s':>8s} {'floorcal s':>10s} {'ratio':>7s} {'rel. diff':>9s}")
    for name, method, peer, peer_s, ours, ratio, agree in rows:
        print(f"{name:24s} {method:6s} {peer:40s} {peer_s:8.3f} {ours:10.3f} {ratio:7.1f} {agree:9.1e}")
    results["settings"]["load_average_at_end"] = os.getloadavg()
    print(f"load average (1, 5, 15 min) at start {results['settings']['load_average_at_start']}, "
          f"at end {results['settings']['load_average_at_end']}: other work on a 2-core machine slows every row")
    out = Path(__file__).parent / "results" / "bench_error_field.json"
    out.write_text(json.dumps(results, indent=2) + "\n")
    print(f"\nwrote {out}")


if __name__ == "__main__":
    main()
