#!/usr/bin/env python3
"""Peer comparison: MagTrack (PyPI `magtrack`, CPU path) and magservo on the same images.

Both trackers get the same generated data (magservo's physical bead model): a z-stack for the
look-up table (-7 .. -4 um in 100 nm steps, 128x128, 1e4 e- per background pixel, 16-bit) and a
stack of a bead diffusing in 3-D with ground truth. Each builds its own table from the z-stack
and tracks the test stack; the script prints bias and precision against the truth, and speed.

Usage (after `cargo build --release`):
    python3 -m venv /tmp/mt && /tmp/mt/bin/pip install magtrack tifffile
    /tmp/mt/bin/python scripts/compare_magtrack.py [--frames 200] [--bin target/release/magservo]

MagTrack's pixel convention is taken from its own docs (x = column, y = row, pixel centres at
integers); a constant offset between the conventions would show up as bias and is printed.
Note: MagTrack's function `qi` is not the published quadrant-interpolation algorithm; its
default pipeline (`stack_to_xyzp`: centre of mass, auto-convolution, radial profile, z by
parabolic fit of the Pearson correlation with the table) is what is compared here.
"""
import argparse
import csv
import os
import subprocess
import sys
import tempfile
import time
import warnings

import numpy as np

warnings.filterwarnings("ignore")
import magtrack  # noqa: E402
import tifffile  # noqa: E402


def run(cmd):
    out = subprocess.run(cmd, capture_output=True, text=True)
    if out.returncode != 0:
        sys.exit(f"{' '.join(cmd)} failed:\n{out.stdout}{out.stderr}")
    return out.stdout


def read_csv(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def stats(err):
    err = np.asarray(err, dtype=float)
    return err.mean(), err.std(ddof=1), np.sqrt((err ** 2).mean())


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--bin", default="target/release/magservo")
    ap.add_argument("--seed", type=int, default=7)
    a = ap.parse_args()
    d = tempfile.mkdtemp(prefix="magtrack_cmp_")
    zdir, tdir = os.path.join(d, "z"), os.path.join(d, "t")
    run([a.bin, "generate", "beads", "--kind", "zstack", "--out", zdir, "--z-start-um", "-7",
         "--z-step-um", "0.1", "--frames", "31", "--seed", str(a.seed)])
    run([a.bin, "generate", "beads", "--kind", "track", "--out", tdir, "--frames", str(a.frames),
         "--z-um", "-5.5", "--step-px", "0.2", "--seed", str(a.seed + 1)])
    truth = read_csv(os.path.join(tdir, "truth.csv"))
    tx = np.array([float(r["x_px"]) for r in truth])
    ty = np.array([float(r["y_px"]) for r in truth])
    tz = np.array([float(r["z_um"]) for r in truth]) * 1e3  # nm

    # --- magservo ---
    lut = os.path.join(d, "bead.lut.csv")
    pos = os.path.join(d, "pos.csv")
    run([a.bin, "calibrate", "zlut", os.path.join(zdir, "stack.tif"), "--z-csv",
         os.path.join(zdir, "z.csv"), "--out", lut])
    t0 = time.perf_counter()
    run([a.bin, "track", os.path.join(tdir, "stack.tif"), "--lut", lut, "--out", pos])
    ours_s = time.perf_counter() - t0
    got = read_csv(pos)
    ox = np.array([float(r["x_px"]) for r in got])
    oy = np.array([float(r["y_px"]) for r in got])
    oz = np.array([float(r["z_um"]) for r in got]) * 1e3

    # --- MagTrack (CPU) ---
    zs = tifffile.imread(os.path.join(zdir, "stack.tif")).astype(np.float64)  # (n, h, w)
    zref = np.array([float(r["z_um"]) for r in read_csv(os.path.join(zdir, "z.csv"))]) * 1e3
    st = tifffile.imread(os.path.join(tdir, "stack.tif")).astype(np.float64)
    zstack = np.ascontiguousarray(np.transpose(zs, (1, 2, 0)))
    stack = np.ascontiguousarray(np.transpose(st, (1, 2, 0)))
    _, _, _, profiles = magtrack.stack_to_xyzp(zstack)
    zlut = np.vstack([zref[None, :], profiles])
    t0 = time.perf_counter()
    mx, my, mz, _ = magtrack.stack_to_xyzp(stack, zlut)
    mt_s = time.perf_counter() - t0

    n = len(tx)
    rows = []
    for name, x, y, z, secs, note in [
        ("magservo track", ox, oy, oz, ours_s, "whole command: TIFF read, CSV write"),
        ("MagTrack stack_to_xyzp (CPU)", mx, my, mz, mt_s, "NumPy, frames in memory"),
    ]:
        bx, sx, _ = stats(x - tx)
        by, sy, _ = stats(y - ty)
        bz, sz, rz = stats(z - tz)
        rows.append((name, bx, sx, by, sy, bz, sz, rz, n / secs, note))
    print(f"{n} frames 128x128, 1e4 e-/px, bead r = 2.25 um at 60x, z around -5.5 um, "
          f"table -7..-4 um in 100 nm steps; data in {d}")
    print("| tracker | x bias (px) | x std (px) | y bias (px) | y std (px) | z bias (nm) "
          "| z std (nm) | z rms (nm) | frames/s | timing covers |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r[0]} | {r[1]:+.4f} | {r[2]:.4f} | {r[3]:+.4f} | {r[4]:.4f} | {r[5]:+.2f} "
              f"| {r[6]:.2f} | {r[7]:.2f} | {r[8]:.0f} | {r[9]} |")


if __name__ == "__main__":
    main()
