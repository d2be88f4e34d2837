"""Score `magservo track` positions against gen.py's truth and Cramér-Rao bound.
Usage: python score.py OUT/10000/truth.csv positions.csv"""
import csv, sys, math
truth = {int(r["frame"]): r for r in csv.DictReader(open(sys.argv[1]))}
pos = list(csv.DictReader(open(sys.argv[2])))
ex, ey, ez, rx, ry, rz, worst = [], [], [], [], [], [], []
empty = 0
for r in pos:
    t = truth[int(r["frame"])]
    if not r["x_px"] or not r["z_um"]:
        empty += 1
        continue
    dx = float(r["x_px"]) - float(t["x_px"])
    dy = float(r["y_px"]) - float(t["y_px"])
    dz = (float(r["z_um"]) - float(t["z_um"])) * 1e3
    cx, cy, cz = float(t["crb_x_px"]), float(t["crb_y_px"]), float(t["crb_z_nm"])
    ex.append(dx); ey.append(dy); ez.append(dz)
    rx.append(dx / cx); ry.append(dy / cy); rz.append(dz / cz)
    worst.append((abs(dz / cz), int(r["frame"]), dz, float(t["z_um"]), r["quality"]))
rms = lambda v: math.sqrt(sum(a * a for a in v) / len(v))
mean = lambda v: sum(v) / len(v)
crbx = rms([float(t["crb_x_px"]) for t in truth.values()])
crbz = rms([float(t["crb_z_nm"]) for t in truth.values()])
print(f"rows {len(pos)}, empty {empty}")
print(f"x err rms {rms(ex):.5f} px (mean {mean(ex):+.5f}), y {rms(ey):.5f} px; CRB rms {crbx:.5f} px; err/CRB rms x {rms(rx):.2f} y {rms(ry):.2f}")
print(f"z err rms {rms(ez):.3f} nm (mean {mean(ez):+.3f}); CRB rms {crbz:.3f} nm; err/CRB rms {rms(rz):.2f}")
worst.sort(reverse=True)
print("worst z/CRB frames:", [(round(w[0], 1), w[1], round(w[2], 2), round(w[3], 2), w[4]) for w in worst[:6]])
big = [w for w in worst if w[0] > 5]
print("frames beyond 5 CRB:", len(big))
