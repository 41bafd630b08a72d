"""Writes the ascii PCD fixtures; PCL's own writer makes the binary ones from them (Debian's pcl-tools 1.13):

    python make_fixtures.py
    for f in velodyne ouster; do
        pcl_convert_pcd_ascii_binary ${f}_ascii.pcd ${f}_binary.pcd 1
        pcl_convert_pcd_ascii_binary ${f}_ascii.pcd ${f}_binary_compressed.pcd 2
    done

velodyne: an unorganized cloud as the ROS driver's (x y z intensity ring time), one NaN point.
ouster: an organized 8×48 cloud (HEIGHT > 1) with NaN and all-zero pixels, uint16 intensity, a 1-byte field.
"""

import numpy as np

HEADER = ("# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS {fields}\nSIZE {size}\nTYPE {type}\n"
          "COUNT {count}\nWIDTH {width}\nHEIGHT {height}\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {points}\nDATA ascii\n")


def write(name: str, fields: str, size: str, kind: str, height: int, rows: list[list]) -> None:
    n = len(rows)
    with open(name, "w") as fh:
        fh.write(HEADER.format(fields=fields, size=size, type=kind, count=" ".join("1" * len(fields.split())),
                               width=n // height, height=height, points=n))
        for row in rows:
            fh.write(" ".join(repr(float(v)) if isinstance(v, np.floating) else str(v) for v in row) + "\n")


rng = np.random.default_rng(0)
xyz = rng.normal(0, 10, (50, 3)).astype(np.float32)
xyz[7] = np.nan
rows = [[*xyz[i], np.float32(rng.integers(0, 255)), int(rng.integers(0, 64)), np.float32(rng.random())]
        for i in range(50)]
write("velodyne_ascii.pcd", "x y z intensity ring time", "4 4 4 4 2 4", "F F F F U F", 1, rows)

H, W = 8, 48
az = np.linspace(-np.pi, np.pi, W, endpoint=False)
el = np.deg2rad(np.linspace(15, -15, H))
r = rng.uniform(2, 40, (H, W))
x = (r * np.cos(el)[:, None] * np.cos(az)[None]).astype(np.float32)
y = (r * np.cos(el)[:, None] * np.sin(az)[None]).astype(np.float32)
z = (r * np.sin(el)[:, None] * np.ones(W)).astype(np.float32)
nan = rng.random((H, W)) < 0.2
zero = ~nan & (rng.random((H, W)) < 0.1)
for a in (x, y, z):
    a[nan], a[zero] = np.nan, 0
rows = [[x[i, j], y[i, j], z[i, j], 1000 * j, int(rng.integers(0, 4000)), int(rng.integers(0, 255)), i]
        for i in range(H) for j in range(W)]
write("ouster_ascii.pcd", "x y z t intensity reflectivity ring", "4 4 4 4 2 2 1", "F F F U U U U", H, rows)
