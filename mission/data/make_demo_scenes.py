"""Regenerate the bundled demo scenes: python mission/data/make_demo_scenes.py mission/data/scenes/demo-2d.json

The sketch is top-down (north up, east right); the scene file stores rows[i] = cell (i, j), i.e. one string per x column."""
import json
import sys

import numpy as np

from planner.scene import encode_occupancy, occupancy_from_rows, occupancy_to_rows

# top-down sketch, y from 15 (top) down to 0; x left to right
sketch = ["................", "................", "................", "................", ".#######........", ".#######........", ".######.........", "................", "......##....###.", ".#######....###.", ".#######....###.", ".#######........", "................", "................", "................", "................"]
assert len(sketch) == 16 and all(len(r) == 16 for r in sketch)
ny = len(sketch); nx = len(sketch[0])
# WGS-84 place of the map's ENU origin, chosen so that the start cell's centre on the ground,
# (0.75, 0.5, 0) m, is PX4 SITL's default home, where `vantage sim` puts its vehicle
geo = {"latitude": 47.3977375031, "longitude": 8.5455840656, "altitude": 488.0}
blocked = occupancy_from_rows(sketch[::-1]).T  # sketch row r is y = ny - 1 - r, its characters x
rows = occupancy_to_rows(blocked)
scene2 = {
  "format": "vantage.scene/1",
  "name": "demo-2d",
  "description": "the paper's demonstration: 4x4 m, three obstacles, best viewpoint between two of them behind a narrow passage",
  "resolution": 0.25, "origin": [0.0, 0.0],
  "occupancy": rows, "start": [3, 2], "connectivity": 8, "gamma": 0.9,
  "poi": {"position": [2.5, 1.75], "facing": [0.0, 1.0]},
  "tether": {"max_length": 6.0}, "altitude": 1.5, "geo": geo,
}
json.dump(scene2, open(sys.argv[1], "w"), indent=1)

nz = 8
b3 = np.zeros((nx, ny, nz), bool)
b3[:, :, :6] = blocked[:, :, None]
occ3 = encode_occupancy(b3)
scene3 = {
  "format": "vantage.scene/1",
  "name": "demo-3d",
  "description": "the demonstration space in 3-D: 4x4x2 m, the same three obstacles, 1.5 m tall",
  "resolution": 0.25, "origin": [0.0, 0.0, 0.0],
  "occupancy": occ3, "start": [3, 2, 4], "connectivity": 26, "gamma": 0.9,
  "poi": {"position": [2.5, 1.75, 0.25], "facing": [0.0, 1.0, 0.0]},
  "tether": {"max_length": 6.0}, "geo": geo,
}
json.dump(scene3, open(sys.argv[1].replace("2d", "3d"), "w"), separators=(",", ":"))
