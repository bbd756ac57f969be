"""Raster corridor masks: cells within a radius of a route, drawn with OpenCV.

``cv2.polylines`` with a thick round-capped pen on the route's bounding box is the fast way
(about 1 ms for a 192-cell corridor on an 8 M-cell grid); an exact Euclidean distance
transform is used where the route is a cell set rather than a line.
"""

from __future__ import annotations

import cv2
import numpy as np

#: (r0, c0, r1, c1): rows r0..r1-1, cols c0..c1-1.
BBox = tuple[int, int, int, int]

#: Douglas-Peucker tolerance (cells) for simplifying routes before drawing them thick.
_SIMPLIFY_CELLS = 1.0


def _bbox_around(rows: np.ndarray, cols: np.ndarray, radius: int, shape: tuple[int, int]) -> BBox:
    h, w = shape
    return (
        max(0, int(rows.min()) - radius),
        max(0, int(cols.min()) - radius),
        min(h, int(rows.max()) + radius + 1),
        min(w, int(cols.max()) + radius + 1),
    )


def polyline_corridor(
    route_rc: np.ndarray, radius_cells: int, shape: tuple[int, int]
) -> tuple[BBox, np.ndarray]:
    """Cells within about ``radius_cells`` of the polyline through ``route_rc`` ((n, 2) row, col).

    Returns ``(bbox, mask)`` with ``mask`` a bool array of the bbox's size.  The pen is
    ``2 * radius`` cells wide with round caps (OpenCV's thick pen reaches about half a cell
    beyond half its width), so every cell within ``radius - 0.5`` of the line is inside and
    none farther than ``radius + 1`` (``radius + 2`` for radii >= 4, where long routes are
    simplified to within one cell first).  OpenCV draws at most 32767 px thick; wider radii fall
    back to :func:`cells_corridor`.
    """
    route = np.asarray(route_rc, dtype=np.int64).reshape(-1, 2)
    radius = int(radius_cells)
    bbox = _bbox_around(route[:, 0], route[:, 1], radius, shape)
    r0, c0, r1, c1 = bbox
    if 2 * radius > 32767:
        return cells_corridor(route, radius, shape)
    canvas = np.zeros((r1 - r0, c1 - c0), dtype=np.uint8)
    pts = np.stack([route[:, 1] - c0, route[:, 0] - r0], axis=1).astype(np.int32)
    keep = np.ones(len(pts), dtype=bool)
    keep[1:] = np.any(pts[1:] != pts[:-1], axis=1)
    pts = pts[keep]
    if len(pts) == 1:
        cv2.circle(canvas, (int(pts[0, 0]), int(pts[0, 1])), radius, 1, thickness=-1)
        return bbox, canvas.view(bool)
    pen = 2 * radius
    if len(pts) > 2 and radius >= 4:
        # a pixel route has a vertex per cell and each thick segment costs ~radius**2 to
        # draw: simplify to within _SIMPLIFY_CELLS and widen the pen by as much
        pts = cv2.approxPolyDP(pts.reshape(-1, 1, 2), _SIMPLIFY_CELLS, False).reshape(-1, 2)
        pen += 2 * int(np.ceil(_SIMPLIFY_CELLS))
    cv2.polylines(canvas, [pts.reshape(-1, 1, 2)], False, 1, thickness=max(1, pen))
    return bbox, canvas.view(bool)


def cells_corridor(
    cells_rc: np.ndarray, radius_cells: float, shape: tuple[int, int]
) -> tuple[BBox, np.ndarray]:
    """Cells within Euclidean distance ``radius_cells`` of any cell of ``cells_rc`` ((n, 2)).

    Exact (OpenCV's precise L2 distance transform) on the bbox of the cells grown by the
    radius.  Returns ``(bbox, mask)`` as :func:`polyline_corridor` does.
    """
    cells = np.asarray(cells_rc, dtype=np.int64).reshape(-1, 2)
    radius = int(np.ceil(radius_cells))
    bbox = _bbox_around(cells[:, 0], cells[:, 1], radius, shape)
    r0, c0, r1, c1 = bbox
    seed = np.zeros((r1 - r0, c1 - c0), dtype=bool)
    seed[cells[:, 0] - r0, cells[:, 1] - c0] = True
    return bbox, _dilate(seed, radius_cells)


def node_corridor(
    node_of_cell: np.ndarray, node_ids: np.ndarray, radius_cells: float, n_nodes: int | None = None
) -> tuple[BBox, np.ndarray]:
    """Cells whose node (``node_of_cell``, int (H, W), negative = none) is in ``node_ids``,
    dilated by ``radius_cells`` (exact Euclidean).  Returns ``(bbox, mask)``; an empty node set
    gives an empty bbox ``(0, 0, 0, 0)``.
    """
    shape = node_of_cell.shape
    ids = np.asarray(node_ids, dtype=np.int64).ravel()
    top = int(n_nodes) if n_nodes is not None else int(max(node_of_cell.max(), ids.max(initial=-1))) + 1
    selected = np.zeros(max(top, 1) + 1, dtype=bool)  # last slot catches negative ids
    ids = ids[(ids >= 0) & (ids < top)]
    selected[ids] = True
    lookup = np.where(node_of_cell >= 0, node_of_cell, top)
    member = selected[lookup]
    rows = np.flatnonzero(member.any(axis=1))
    if rows.size == 0:
        return (0, 0, 0, 0), np.zeros((0, 0), dtype=bool)
    cols = np.flatnonzero(member[rows[0] : rows[-1] + 1].any(axis=0))
    radius = int(np.ceil(radius_cells))
    bbox = _bbox_around(rows[[0, -1]], cols[[0, -1]], radius, shape)
    r0, c0, r1, c1 = bbox
    return bbox, _dilate(member[r0:r1, c0:c1], radius_cells)


def _dilate(seed: np.ndarray, radius_cells: float) -> np.ndarray:
    """Cells within Euclidean ``radius_cells`` of a True cell of ``seed``."""
    if not seed.any():
        return seed.copy()
    inv = np.where(seed, 0, 255).astype(np.uint8)
    dist = cv2.distanceTransform(inv, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    return dist <= np.float32(radius_cells) + np.float32(1e-4)


def full_mask(bbox: BBox, sub: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """The bool (H, W) grid mask with ``sub`` placed at ``bbox`` and False elsewhere."""
    out = np.zeros(shape, dtype=bool)
    r0, c0, r1, c1 = bbox
    out[r0:r1, c0:c1] = sub
    return out
