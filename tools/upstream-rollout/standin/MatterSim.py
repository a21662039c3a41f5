"""A stand-in for the Matterport3D simulator's Python module (`MatterSim`), without rendering.

The upstream agent only uses the simulator for its navigation graph: where the agent stands,
which way it faces and which neighbours each discretised view shows. This module serves exactly
that from the connectivity JSON files, following the simulator's documented semantics
(peteanderson80/Matterport3DSimulator, `Simulator::populateNavigable`,
`setHeadingElevation`, `makeAction`), re-implemented here:

- positions are the camera positions of the poses (`pose[3], pose[7], pose[11]`);
- a neighbour is any *included* viewpoint marked `unobstructed`;
- with discretised angles, heading snaps to the nearest multiple of 30 degrees (rounding half
  away from zero) and elevation to -30/0/+30 degrees (thresholds at +-15 degrees);
  `viewIndex = 12 * row + column`;
- `navigableLocations` of a view: the current location first, then every neighbour whose
  horizontal direction is within half the horizontal field of view of the camera heading,
  where the simulator takes that half-angle as `vfov * width / height / 2` (40 degrees at
  640x480, VFOV 60); sorted by `sqrt(rel_heading^2 + rel_elevation^2)`;
- `makeAction(index, dh, de)` moves to `navigableLocations[index]`, then turns by one 30 degree
  step in the sign of `dh` and `de`.

Not a renderer: `rgb` and `depth` are absent (the agent reads precomputed features).
"""

import json
import math
import os


class Viewpoint:
    def __init__(self, viewpointId, ix, x, y, z, rel_heading=0.0, rel_elevation=0.0, rel_distance=0.0):
        self.viewpointId = viewpointId
        self.ix = ix
        self.x, self.y, self.z = x, y, z
        self.rel_heading = rel_heading
        self.rel_elevation = rel_elevation
        self.rel_distance = rel_distance


class SimState:
    def __init__(self):
        self.scanId = None
        self.step = 0
        self.location = None
        self.heading = 0.0
        self.elevation = 0.0
        self.viewIndex = 0
        self.navigableLocations = []


HEADING_COUNT = 12
ELEVATION_INCREMENT = math.pi / 6.0


class _Scan:
    def __init__(self, path):
        with open(path) as f:
            data = json.load(f)
        self.ids = [item['image_id'] for item in data]
        self.index = {vp: i for i, vp in enumerate(self.ids)}
        self.pos = [(item['pose'][3], item['pose'][7], item['pose'][11]) for item in data]
        self.adj = []
        for i, item in enumerate(data):
            nbrs = []
            if item['included']:
                for j, ok in enumerate(item['unobstructed']):
                    if ok and j != i and data[j]['included']:
                        nbrs.append(j)
            self.adj.append(nbrs)


class Simulator:
    def __init__(self):
        self.state = SimState()
        self.width, self.height, self.vfov = 320, 240, 0.8
        self.nav_graph_path = './connectivity'
        self.discretize = False
        self._scans = {}

    # Settings the agent calls; rendering-related ones are accepted and ignored.
    def setDatasetPath(self, path):
        pass

    def setNavGraphPath(self, path):
        self.nav_graph_path = path

    def setRenderingEnabled(self, value):
        pass

    def setDiscretizedViewingAngles(self, value):
        self.discretize = bool(value)

    def setCameraResolution(self, width, height):
        self.width, self.height = width, height

    def setCameraVFOV(self, vfov):
        self.vfov = vfov

    def setBatchSize(self, n):
        if n != 1:
            raise ValueError('the stand-in simulates one agent per Simulator')

    def setDepthEnabled(self, value):
        pass

    def setPreloadingEnabled(self, value):
        pass

    def initialize(self):
        pass

    def _scan(self, scan_id):
        if scan_id not in self._scans:
            path = os.path.join(self.nav_graph_path, '%s_connectivity.json' % scan_id)
            self._scans[scan_id] = _Scan(path)
        return self._scans[scan_id]

    def _set_heading_elevation(self, heading, elevation):
        s = self.state
        h = math.fmod(heading, 2 * math.pi)
        while h < 0.0:
            h += 2 * math.pi
        if not self.discretize:
            raise NotImplementedError('the stand-in supports discretised viewing angles only')
        inc = 2 * math.pi / HEADING_COUNT
        step = int(math.floor(h / inc + 0.5))  # C's lround for non-negative values
        if step == HEADING_COUNT:
            step = 0
        s.heading = step * inc
        if elevation < -ELEVATION_INCREMENT / 2.0:
            s.elevation, s.viewIndex = -ELEVATION_INCREMENT, step
        elif elevation > ELEVATION_INCREMENT / 2.0:
            s.elevation, s.viewIndex = ELEVATION_INCREMENT, step + 2 * HEADING_COUNT
        else:
            s.elevation, s.viewIndex = 0.0, step + HEADING_COUNT

    def _populate_navigable(self):
        s = self.state
        scan = self._scan(s.scanId)
        here = s.location.ix
        hx, hy, hz = scan.pos[here]
        adjusted = math.pi / 2.0 - s.heading
        cam = (math.cos(adjusted), math.sin(adjusted))
        cos_half_hfov = math.cos(self.vfov * self.width / self.height / 2.0)
        nav = [s.location]
        for i in scan.adj[here]:
            x, y, z = scan.pos[i]
            dx, dy, dz = x - hx, y - hy, z - hz
            dist = math.sqrt(dx * dx + dy * dy + dz * dz)
            flat = math.sqrt(dx * dx + dy * dy)
            rel_elevation = math.atan2(dz, flat) - s.elevation
            if flat == 0.0:
                continue
            cos_angle = (dx * cam[0] + dy * cam[1]) / flat
            if cos_angle >= cos_half_hfov:
                rel_heading = math.atan2(dx * cam[1] - dy * cam[0], dx * cam[0] + dy * cam[1])
                nav.append(Viewpoint(scan.ids[i], i, x, y, z, rel_heading, rel_elevation, dist))
        nav.sort(key=lambda v: math.sqrt(v.rel_heading ** 2 + v.rel_elevation ** 2))
        s.navigableLocations = nav

    def newEpisode(self, scanIds, viewpointIds, headings, elevations):
        s = self.state
        s.step = 0
        s.scanId = scanIds[0]
        self._set_heading_elevation(headings[0], elevations[0])
        scan = self._scan(s.scanId)
        ix = scan.index[viewpointIds[0]]
        x, y, z = scan.pos[ix]
        s.location = Viewpoint(viewpointIds[0], ix, x, y, z)
        self._populate_navigable()

    def makeAction(self, index, heading, elevation):
        s = self.state
        index, heading, elevation = index[0], heading[0], elevation[0]
        if index < 0 or index >= len(s.navigableLocations):
            raise ValueError('MatterSim: Invalid action index: %d' % index)
        loc = s.navigableLocations[index]
        s.location = Viewpoint(loc.viewpointId, loc.ix, loc.x, loc.y, loc.z)
        s.step += 1
        inc = 2 * math.pi / HEADING_COUNT
        dh = inc if heading > 0 else (-inc if heading < 0 else 0.0)
        de = ELEVATION_INCREMENT if elevation > 0 else (-ELEVATION_INCREMENT if elevation < 0 else 0.0)
        self._set_heading_elevation(s.heading + dh, s.elevation + de)
        self._populate_navigable()

    def getState(self):
        return [self.state]
