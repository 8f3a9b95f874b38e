"""Exercise 7 (***): one LiDAR ray against a rotated rectangle.

Mirrors: env.py, `lidar_scan` (its "segment/rectangle intersection" block, highway-env's
utils.distance_to_rect), which casts 64 such rays per CAV against every vehicle at once.
Paper: §III-D, "LiDAR-like method using raycasting ... 80-meter range ... 64 rays".

The ray is the SEGMENT from `origin` to origin + max_range * (cos angle, sin angle). The obstacle is a
rectangle centred at `center`, `length` along its heading and `width` across it, turned by `heading`
(radians, counter-clockwise from +x). Return the distance from the origin to the first point of the
segment inside the rectangle, or max_range when the segment misses it.

A way in (the slab method): express the ray in the rectangle's own frame (translate by -center,
rotate by -heading); there the rectangle is |x| <= length/2, |y| <= width/2. Along each axis the ray
is inside between two parameters t (a "slab"); the ray is inside the rectangle on the overlap of the
two t-intervals, and the segment is t in [0, 1]. Entry = the larger of the two lower ends. Mind a
ray parallel to an axis (no division by zero: it is inside that slab for every t, or for none).
The origin is never inside the rectangle (the LiDAR skips the observer's own body).

Inputs: origin (2,) [m]; angle float [rad]; center (2,) [m]; heading float [rad];
length, width float [m]; max_range float [m] (env.LIDAR_RANGE = 80). Returns a float [m].

Check: python -m exercises.check 7 (hand-made rays, then every ray of 360-ray scans of random scenes,
against env.lidar_scan)
"""

import numpy as np


def ray_distance(origin: np.ndarray, angle: float, center: np.ndarray, heading: float, length: float,
                 width: float, max_range: float = 80.0) -> float:
    """Distance along the ray at `angle` from `origin` to the rotated rectangle, or max_range."""
    #######################
    #                     #
    #   YOUR CODE HERE    #
    #                     #
    #######################
    raise NotImplementedError("exercise 7: fill in ray_distance in exercises/ex07_lidar_ray.py")
