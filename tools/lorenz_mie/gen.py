"""Outside-data check of magservo track (issue 15 item 1): a 101-plane z-stack and a 200-frame
sequence with the bead at independent random positions (±4 px, z over 8 µm), 128x128
16-bit, Poisson noise at 10^4 and 10^3 electrons per background pixel (OUT/10000, OUT/1000);
the Cramér-Rao bound per frame from the Fisher information of the noiseless model (Poisson,
interpolated in z from a grid at the frame's centre). UNPOL=1: unpolarised light (x and y
polarised intensities averaged: radially symmetric), else x-polarised (cos 2φ rings).
Usage: [UNPOL=1] python gen.py OUT   (numpy, scipy, tifffile; a few minutes)"""
import sys, csv, os
import numpy as np
import tifffile
import lm

OUT = sys.argv[1]
LEVELS = [(1e4, 16.0), (1e3, 2.0)]  # electrons per background pixel, e- per ADU
os.makedirs(OUT, exist_ok=True)
rng = np.random.default_rng(7)
W = H = 128
C = 63.5 + 0.3  # the z-stack's bead, px (off the pixel grid's symmetry)


def expose(mu, n_bg, gain):
    e = rng.poisson(n_bg * mu)
    return np.clip(np.round(e / gain), 0, 65535).astype(np.uint16)


def crb1(x, y, z):
    """sqrt of the CRB diagonal for (x px, y px, z m) at one electron per background pixel
    (Poisson); divide by sqrt(N) for N."""
    d = [(0.01, 0, 0), (0, 0.01, 0), (0, 0, 2e-9)]
    mu = lm.image(x, y, z, W, H)
    g = []
    for dx, dy, dz in d:
        p = lm.image(x + dx, y + dy, z + dz, W, H)
        m = lm.image(x - dx, y - dy, z - dz, W, H)
        g.append(((p - m) / (2 * (dx + dy + dz))).ravel())
    g = np.array(g)
    F = (g / mu.ravel()) @ g.T
    return np.sqrt(np.diag(np.linalg.inv(F)))


zs_stack = np.round(np.arange(101) * 0.1 + 3.0, 4)
mus_stack = [lm.image(C, C, z * 1e-6, W, H) for z in zs_stack]
n = 200
xs = C + rng.uniform(-4, 4, n)
ys = C + rng.uniform(-4, 4, n)
zs = rng.uniform(4.0, 12.0, n)
mus = [lm.image(x, y, z * 1e-6, W, H) for x, y, z in zip(xs, ys, zs)]
zg = np.arange(3.75, 12.26, 0.25)
cg = np.array([crb1(C, C, z * 1e-6) for z in zg])
print("peak I", max(m.max() for m in mus_stack + mus))
for n_bg, gain in LEVELS:
    d = f"{OUT}/{int(n_bg)}"
    os.makedirs(d, exist_ok=True)
    tifffile.imwrite(f"{d}/zstack.tif", np.array([expose(m, n_bg, gain) for m in mus_stack]), photometric="minisblack")
    with open(f"{d}/z.csv", "w") as f:
        f.write("z_um\n" + "".join(f"{z}\n" for z in zs_stack))
    tifffile.imwrite(f"{d}/seq.tif", np.array([expose(m, n_bg, gain) for m in mus]), photometric="minisblack")
    with open(f"{d}/truth.csv", "w") as f:
        f.write("frame,x_px,y_px,z_um,crb_x_px,crb_y_px,crb_z_nm\n")
        for i, (x, y, z) in enumerate(zip(xs, ys, zs)):
            c = [np.interp(z, zg, cg[:, k]) / np.sqrt(n_bg) for k in range(3)]
            f.write(f"{i},{x},{y},{z},{c[0]},{c[1]},{c[2] * 1e9}\n")
