"""Pure numerical core: arrays and dataclasses in, arrays and dataclasses out.

Nothing in this package opens files, parses YAML or imports click.
Coordinate convention: points are ``(n, 2) float64`` arrays of ``(x, y)`` pixel coordinates;
images are indexed ``image[row, col]`` with ``x = col`` and ``y = row``. A contour is
"counter-clockwise" when its shoelace signed area in these (x, y) numbers is positive
(on screen, where y points down, it looks clockwise).
"""
