"""Simulated crops carry enough fine detail for local features across viewpoints 30 m apart (XFeat + MAGSAC)."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from spotter.camera import Camera, Intrinsics, Pose
from spotter.sim.appearance import Appearance
from spotter.sim.city import SimCity
from spotter.sim.render import Renderer


@pytest.mark.slow
def test_xfeat_homography_between_crops_30m_apart():
    from spotter.vision.features import get_extractor
    from spotter.vision.matching import MutualNearestNeighbour

    city = SimCity.build("eixample", seed=0)
    renderer = Renderer(city)
    edges = sorted(city.map.roads.edges(data=True), key=lambda e: tuple(sorted((str(e[0]), str(e[1])))))
    line = edges[10][2]["geometry"]
    a = np.asarray(line.interpolate(line.length / 2 - 15).coords[0])
    b = np.asarray(line.interpolate(line.length / 2 + 15).coords[0])
    t = (b - a) / np.linalg.norm(b - a)
    n = np.array([-t[1], t[0]])
    target = (a + b) / 2 + n * 11.0  # a facade point across the street, midway between the two viewpoints
    cams, renders = [], []
    for k, p in enumerate((a - n * 2.0, b - n * 2.0)):
        v = target - p
        cam = Camera(
            Intrinsics.from_fov(640, 640, 90.0),
            Pose.from_heading([p[0], p[1], 2.5], math.degrees(math.atan2(v[0], v[1])), 10.0),
        )
        cams.append(cam)
        renders.append(renderer.render(cam, Appearance.mapping(np.random.default_rng(k))))  # two capture days
    assert np.linalg.norm(cams[0].pose.C - cams[1].pose.C) == pytest.approx(30.0, abs=0.01)
    ext = get_extractor("xfeat")
    f0 = ext.extract(renders[0].rgb, 2048, renders[0].mask)
    f1 = ext.extract(renders[1].rgb, 2048, renders[1].mask)
    m = MutualNearestNeighbour(0.82).match(f0, f1, (640, 640), (640, 640))
    p0, p1 = f0.keypoints[m.idx0], f1.keypoints[m.idx1]
    H, inliers = cv2.findHomography(p0, p1, cv2.USAC_MAGSAC, 4.0)
    assert H is not None and int(inliers.sum()) >= 40
    # the inliers are true correspondences: lift with rendered depth, reproject into the other view
    ij = np.round(p0).astype(int)
    X = cams[0].unproject(p0, renders[0].depth[ij[:, 1], ij[:, 0]])
    uv, _ = cams[1].project(X)
    err = np.linalg.norm(uv - p1, axis=1)[inliers.ravel() > 0]
    assert np.mean(err < 6.0) > 0.85  # XFeat keypoints on oblique facades are good to a few pixels
