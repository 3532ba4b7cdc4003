"""Write sky.exr, the procedural sky of envmap.xml (run: python make_sky.py; CC0, part of this project).

A lat-long map in Mitsuba's envmap convention (+y up, u -> phi, v -> theta): a blue-to-white sky
gradient, a small bright sun-like blob at ``SUN`` and a dim lower hemisphere.
"""

import numpy as np
import OpenEXR

W, H = 512, 256
SUN = np.array([0.75, 0.45, 0.5])
SUN /= np.linalg.norm(SUN)

v, u = np.meshgrid((np.arange(H) + 0.5) / H, (np.arange(W) + 0.5) / W, indexing="ij")
theta, phi = v * np.pi, u * 2 * np.pi
d = np.stack([np.sin(phi) * np.sin(theta), np.cos(theta), -np.cos(phi) * np.sin(theta)], axis=-1)
up = np.clip(d[..., 1], 0.0, 1.0)
zenith, horizon = np.array([0.25, 0.45, 1.0]), np.array([1.0, 1.0, 1.05])
sky = horizon + (zenith - horizon) * up[..., None] ** 0.5
sky = np.where(d[..., 1:2] >= 0, sky, 0.15)
cos_sun = d @ SUN
sky = sky + np.array([300.0, 260.0, 200.0]) * np.exp((cos_sun - 1.0) / 6e-4)[..., None]
OpenEXR.File({"type": OpenEXR.scanlineimage}, {"RGB": sky.astype(np.float32)}).write("sky.exr")
