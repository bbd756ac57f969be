"""Raster building blocks of the hierarchy build: label simplification, connected components,
region adjacency and small-region merging.

Everything works on whole rasters with vectorised numpy, OpenCV distance transforms and two
small numba kernels (union-find labelling, adjacent-pair keys).  Labels are ``uint8`` with
0 = invalid; region ids are ``int32`` with -1 = invalid.  Connectivity is 8 throughout, the
moves of the pixel planner.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numba
import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from .errors import InputError

# ---------------------------------------------------------------------------------------------
# MorphSimplify


def simplify_labels(label: np.ndarray, alpha: int) -> np.ndarray:
    """MorphSimplify: a morphological opening then closing of every label at once.

    The structuring element is a disk of diameter ``alpha`` cells.  A valid cell *survives the
    opening* when no label boundary (a 4-adjacent pair of cells with different labels, invalid
    counting as its own label) lies closer than ``(alpha - 1) / 2`` cells, i.e. the disk
    centred on it fits inside its own patch (so strips narrower than ``alpha`` cells, for even
    ``alpha`` ``alpha + 1``, vanish).  Every valid cell then takes the label of its
    nearest survivor: cells covered by a surviving disk keep their label (the opening), and
    the cells the opening removed (patches and strips narrower than the disk, convex corners)
    are filled from the surrounding patches (the closing of the gaps).  Invalid cells stay 0.

    ``alpha`` 0 or 1 is the identity.  If no cell survives (a map smaller than the disk), the
    labels are returned unchanged.  Distances to survivors use OpenCV's 5x5 chamfer
    approximation of the Euclidean distance (within ~2 %); exact ties go to either side.

    Raises :class:`InputError` for a label raster that is not 2-D ``uint8`` or a negative alpha.
    """
    if label.ndim != 2 or label.dtype != np.uint8:
        raise InputError(f"label raster must be 2-D uint8, got {label.ndim}-D {label.dtype}")
    if alpha < 0:
        raise InputError(f"MorphSimplify scale alpha must be >= 0, got {alpha}")
    if alpha <= 1:
        return label.copy()
    valid = label > 0
    radius = (alpha - 1) / 2.0
    # Exact distance of every cell to the nearest boundary cell.
    dist = _distance_to(label_boundary(label))
    survivor = valid & (dist >= radius)
    if not survivor.any():
        return label.copy()
    # Cells closer than `radius` to a survivor lie in its disk, which holds one label: they
    # keep theirs.  The rest take the nearest survivor's label.
    to_survivor, nearest = cv2.distanceTransformWithLabels(
        (~survivor).view(np.uint8), cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL
    )
    keep = to_survivor < radius
    # DIST_LABEL_PIXEL gives each zero pixel (survivor) its own id; read their labels back.
    ids = nearest[survivor]
    label_of_id = np.zeros(int(ids.max()) + 1, dtype=np.uint8)
    label_of_id[ids] = label[survivor]
    out = label_of_id[nearest]
    out[keep] = label[keep]
    out[~valid] = 0
    return out


def _distance_to(target: np.ndarray) -> np.ndarray:
    """Exact Euclidean distance (cells) of every cell to the nearest ``target`` cell."""
    return cv2.distanceTransform((~target).view(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)


def label_boundary(label: np.ndarray) -> np.ndarray:
    """Cells with a 4-neighbour of a different label (both sides of every label edge)."""
    b = np.zeros(label.shape, dtype=bool)
    d = label[:, 1:] != label[:, :-1]
    b[:, 1:] |= d
    b[:, :-1] |= d
    d = label[1:, :] != label[:-1, :]
    b[1:, :] |= d
    b[:-1, :] |= d
    return b


# ---------------------------------------------------------------------------------------------
# Connected components (8-connectivity, equal key)


@numba.njit(cache=True, inline="always")
def _find(parent: np.ndarray, i: int) -> int:
    root = i
    while parent[root] != root:
        root = parent[root]
    while parent[i] != root:  # path compression
        nxt = parent[i]
        parent[i] = root
        i = nxt
    return root


@numba.njit(cache=True, inline="always")
def _union(parent: np.ndarray, a: int, b: int) -> None:
    ra = _find(parent, a)
    rb = _find(parent, b)
    if ra < rb:
        parent[rb] = ra
    elif rb < ra:
        parent[ra] = rb


@numba.njit(cache=True)
def _components8_kernel(key: np.ndarray) -> tuple[np.ndarray, int]:
    h, w = key.shape
    parent = np.empty(h * w, dtype=np.int32)
    for r in range(h):
        for c in range(w):
            i = r * w + c
            parent[i] = i
            k = key[r, c]
            if k < 0:
                continue
            # Decision tree: when N matches, NW, NE and W are already joined to N if they
            # match (they were compared with N or with each other earlier), so one union is
            # enough; otherwise W covers NW (vertical neighbours), NE needs its own union.
            if r > 0 and key[r - 1, c] == k:
                _union(parent, i, i - w)
                continue
            if c > 0 and key[r, c - 1] == k:
                _union(parent, i, i - 1)
            elif r > 0 and c > 0 and key[r - 1, c - 1] == k:
                _union(parent, i, i - w - 1)
            if r > 0 and c + 1 < w and key[r - 1, c + 1] == k:
                _union(parent, i, i - w + 1)
    out = np.full((h, w), -1, dtype=np.int32)
    n = 0
    for r in range(h):
        for c in range(w):
            if key[r, c] < 0:
                continue
            i = r * w + c
            root = _find(parent, i)
            rr = root // w
            rc = root - rr * w
            if root == i:
                out[r, c] = n
                n += 1
            else:
                # roots are the smallest flat index of their component, so already numbered
                out[r, c] = out[rr, rc]
    return out, n


def components8(key: np.ndarray) -> tuple[np.ndarray, int]:
    """8-connected components of cells with equal ``key`` (``key < 0`` = background).

    Returns an ``int32`` raster of component ids ``0..n-1`` numbered in raster order of their
    first cell (-1 on background) and ``n``.
    """
    if key.ndim != 2:
        raise InputError(f"component key raster must be 2-D, got {key.ndim}-D")
    k = np.ascontiguousarray(key, dtype=np.int32)
    out, n = _components8_kernel(k)
    return out, int(n)


# ---------------------------------------------------------------------------------------------
# Region adjacency


@dataclass(frozen=True)
class Adjacency:
    """Undirected region adjacency: pairs ``a < b`` with the number of 8-adjacent cell pairs."""

    a: np.ndarray  # int64
    b: np.ndarray  # int64
    count: np.ndarray  # int64

    @classmethod
    def from_keys(cls, keys: np.ndarray, n: int) -> "Adjacency":
        uniq, cnt = np.unique(keys, return_counts=True)
        return cls(uniq // n, uniq % n, cnt.astype(np.int64))

    def contract(self, mapping: np.ndarray, n_new: int) -> "Adjacency":
        """The adjacency of regions merged by ``mapping`` (old id -> new id), counts summed."""
        a = mapping[self.a].astype(np.int64)
        b = mapping[self.b].astype(np.int64)
        keep = a != b
        a, b, c = a[keep], b[keep], self.count[keep]
        lo = np.minimum(a, b)
        hi = np.maximum(a, b)
        uniq, inv = np.unique(lo * n_new + hi, return_inverse=True)
        cnt = np.bincount(inv, weights=c, minlength=uniq.shape[0]).astype(np.int64)
        return Adjacency(uniq // n_new, uniq % n_new, cnt)


def region_adjacency(region: np.ndarray, n: int) -> Adjacency:
    """Pairs of distinct regions whose cells are 8-adjacent, with cell-pair counts.

    ``region`` is an int raster with ids ``0..n-1`` and -1 for invalid cells (ignored).
    """
    r = np.ascontiguousarray(region, dtype=np.int32)
    keys = _adjacency_keys_kernel(r, np.int64(max(n, 1)))
    return Adjacency.from_keys(keys, max(n, 1))


@numba.njit(cache=True)
def _adjacency_keys_kernel(region: np.ndarray, n: np.int64) -> np.ndarray:
    """``min(a, b) * n + max(a, b)`` for every 8-adjacent cell pair of distinct valid regions
    (each unordered cell pair once: E, SE, S, SW of every cell)."""
    h, w = region.shape
    dr = (0, 1, 1, 1)
    dc = (1, 1, 0, -1)
    out = np.empty(0, dtype=np.int64)
    k = 0
    for phase in range(2):  # count, then fill
        if phase == 1:
            out = np.empty(k, dtype=np.int64)
        k = 0
        for r in range(h):
            for c in range(w):
                a = region[r, c]
                if a < 0:
                    continue
                for j in range(4):
                    rr = r + dr[j]
                    cc = c + dc[j]
                    if rr >= h or cc < 0 or cc >= w:
                        continue
                    b = region[rr, cc]
                    if b < 0 or b == a:
                        continue
                    if phase == 1:
                        lo = min(a, b)
                        hi = max(a, b)
                        out[k] = np.int64(lo) * n + np.int64(hi)
                    k += 1
    return out


# ---------------------------------------------------------------------------------------------
# Small-region merging


def merge_small_regions(
    sizes: np.ndarray, adjacency: Adjacency, min_cells: int
) -> tuple[np.ndarray, int, np.ndarray]:
    """Merge every region smaller than ``min_cells`` into a neighbour, until none is left that
    has a neighbour.

    Each small region joins the neighbour it shares the longest boundary with (ties: the larger
    neighbour, then the lower id); merged groups are re-examined until every group has at least
    ``min_cells`` cells or no neighbour at all (an isolated patch, e.g. a valid island smaller
    than ``min_cells``, stays as it is).  Merging only ever joins adjacent regions, so
    connected regions stay connected.

    Returns ``(mapping, n_groups, representative)``: ``mapping[i]`` is the group of region ``i``
    (``0..n_groups-1``) and ``representative[g]`` the largest original member of group ``g``
    (whose attributes, e.g. the label, the group inherits).
    """
    sizes0 = np.asarray(sizes, dtype=np.int64)
    n = sizes0.shape[0]
    mapping = np.arange(n, dtype=np.int64)
    cur_sizes = sizes0.copy()
    adj = adjacency
    n_cur = n
    while min_cells > 0 and adj.a.shape[0] > 0:
        small = cur_sizes < min_cells
        src = np.concatenate([adj.a, adj.b])
        dst = np.concatenate([adj.b, adj.a])
        w = np.concatenate([adj.count, adj.count])
        keep = small[src]
        if not keep.any():
            break
        src, dst, w = src[keep], dst[keep], w[keep]
        order = np.lexsort((dst, -cur_sizes[dst], -w, src))
        src, dst = src[order], dst[order]
        first = np.ones(src.shape[0], dtype=bool)
        first[1:] = src[1:] != src[:-1]
        s, t = src[first], dst[first]
        graph = coo_matrix((np.ones(s.shape[0], dtype=np.int8), (s, t)), shape=(n_cur, n_cur))
        n_new, step = connected_components(graph, directed=False)
        step = step.astype(np.int64)
        mapping = step[mapping]
        cur_sizes = np.bincount(step, weights=cur_sizes, minlength=n_new).astype(np.int64)
        adj = adj.contract(step, n_new)
        n_cur = n_new
    representative = _largest_member(mapping, sizes0, n_cur)
    return mapping, n_cur, representative


def _largest_member(mapping: np.ndarray, sizes: np.ndarray, n_groups: int) -> np.ndarray:
    order = np.lexsort((np.arange(mapping.shape[0]), -sizes, mapping))
    g = mapping[order]
    first = np.ones(g.shape[0], dtype=bool)
    first[1:] = g[1:] != g[:-1]
    rep = np.empty(n_groups, dtype=np.int64)
    rep[g[first]] = order[first]
    return rep
