"""The map's images for the page, as PNG bytes, cached.

Base layers (hillshaded land cover, hillshaded grade bins) are ``agents.render``'s rasters
(:func:`agents.render.layer_image`), one pixel per displayed cell.  Overlays are transparent:
GSNode and Coarse Region boundaries drawn one pixel wide on the cell edges of an upscaled
raster (so they stay thin against the cells), the blocked cells, and what a change set touched
(its GSNodes tinted, closed ones darker, its changed cells orange).
"""

from __future__ import annotations

import io
import threading
from collections import OrderedDict
from typing import Any, Callable

import numpy as np

from agents.render import (HIGHLIGHT_COLOUR, ChangeHighlight, MapLayers, display_stride,
                           layer_image, stride_sample)
from hophy_store.errors import InputError

__all__ = ["BASE_LAYERS", "OVERLAYS", "png", "base_png", "boundary_png", "blocked_png",
           "highlight_png", "ImageCache", "overlay_scale"]

BASE_LAYERS = ("landcover", "grade")
OVERLAYS = ("gsnodes", "coarse", "blocked")
#: Longest side of an upscaled boundary overlay, in pixels.
MAX_OVERLAY_PX = 1600


def png(rgba: np.ndarray) -> bytes:
    """PNG bytes of an ``(H, W, 4)`` uint8 (or 0..1 float) RGBA array."""
    from PIL import Image

    a = np.asarray(rgba)
    if a.dtype != np.uint8:
        a = np.clip(np.round(a * 255.0), 0, 255).astype(np.uint8)
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(a), mode="RGBA").save(buf, format="PNG", optimize=False)
    return buf.getvalue()


def overlay_scale(shape: tuple[int, int]) -> int:
    """Pixels per displayed cell of a boundary overlay (1..6)."""
    return int(max(1, min(6, MAX_OVERLAY_PX // max(shape))))


def base_png(layers: MapLayers, layer: str) -> bytes:
    """A base layer (``landcover`` or ``grade``), hillshaded, transparent off the map."""
    if layer not in BASE_LAYERS:
        raise InputError(f"unknown base layer {layer!r}; choose one of {', '.join(BASE_LAYERS)}")
    rgba, _s = layer_image(layers, layer)
    return png(rgba)


def boundary_png(ids: np.ndarray, k: int, colour: tuple[int, int, int, int],
                 width: int = 1) -> bytes:
    """Lines ``width`` pixels wide (at most ``k``) on every cell edge between different ids,
    ``k`` pixels a cell; each line runs along the left or top edge of the cell it borders."""
    ids = np.asarray(ids)
    h, w = ids.shape
    mask = np.zeros((h * k, w * k), dtype=bool)
    vert = np.zeros((h, w), dtype=bool)
    vert[:, 1:] = ids[:, 1:] != ids[:, :-1]  # the left edge of cell (r, c)
    hori = np.zeros((h, w), dtype=bool)
    hori[1:, :] = ids[1:, :] != ids[:-1, :]  # the top edge of cell (r, c)
    v, hz = np.repeat(vert, k, axis=0), np.repeat(hori, k, axis=1)
    for t in range(max(1, min(int(width), k))):
        mask[:, t::k] |= v
        mask[t::k, :] |= hz
    out = np.zeros((h * k, w * k, 4), dtype=np.uint8)
    out[mask] = colour
    return png(out)


def blocked_png(layers: MapLayers, blocked_ids: np.ndarray) -> bytes:
    """Blocked cells in near-black (any blocked cell in a displayed block marks it)."""
    g = layers.grid
    s = display_stride(g.shape)
    m = np.zeros(g.n_cells, dtype=bool)
    m[np.asarray(blocked_ids, dtype=np.int64)] = True
    m = _block_any(m.reshape(g.shape), s)
    out = np.zeros(m.shape + (4,), dtype=np.uint8)
    out[m] = (25, 25, 25, 215)
    return png(out)


def _block_any(m: np.ndarray, s: int) -> np.ndarray:
    if s == 1:
        return m
    h, w = m.shape
    H, W = -(-h // s), -(-w // s)
    p = np.zeros((H * s, W * s), dtype=bool)
    p[:h, :w] = m
    return p.reshape(H, s, W, s).any(axis=(1, 3))


def highlight_png(layers: MapLayers, hl: ChangeHighlight) -> bytes:
    """What a change set touched: its GSNodes tinted, the ones it closed darker, its
    changed cells orange."""
    from matplotlib.colors import to_rgb

    g = layers.grid
    s = display_stride(g.shape)
    ids = stride_sample(layers.node_of_cell, s)
    out = np.zeros(ids.shape + (4,), dtype=np.uint8)
    rgb = tuple(int(255 * v) for v in to_rgb(HIGHLIGHT_COLOUR))
    out[np.isin(ids, hl.node_ids) & (ids >= 0)] = (*rgb, 75)
    out[np.isin(ids, hl.closed_node_ids) & (ids >= 0)] = (*rgb, 170)
    if hl.cell_ids.size:
        m = np.zeros(g.n_cells, dtype=bool)
        m[hl.cell_ids] = True
        out[_block_any(m.reshape(g.shape), s)] = (255, 140, 0, 230)
    return png(out)


class ImageCache:
    """PNG bytes by key, made once (``make()``) and kept; the last ``limit`` keys stay."""

    def __init__(self, limit: int = 64) -> None:
        self.limit = int(limit)
        self._data: OrderedDict[Any, bytes] = OrderedDict()
        self._lock = threading.Lock()
        self._making: dict[Any, threading.Lock] = {}
        self.made = 0

    def get(self, key: Any, make: Callable[[], bytes]) -> bytes:
        with self._lock:
            if key in self._data:
                self._data.move_to_end(key)
                return self._data[key]
            lock = self._making.setdefault(key, threading.Lock())
        with lock:  # one maker per key; others wait for it
            with self._lock:
                if key in self._data:
                    return self._data[key]
            data = make()
            with self._lock:
                self._data[key] = data
                self.made += 1
                self._making.pop(key, None)
                while len(self._data) > self.limit:
                    self._data.popitem(last=False)
            return data


def overlay(layers: MapLayers, layer: str) -> bytes:
    """The ``gsnodes`` or ``coarse`` boundary overlay."""
    s = display_stride(layers.grid.shape)
    if layer == "gsnodes":
        ids, colour, width = stride_sample(layers.node_of_cell, s), (30, 30, 30, 150), 1
    elif layer == "coarse":
        ids, colour, width = stride_sample(layers.coarse_of_cell(), s), (0, 0, 0, 255), 2
    else:
        raise InputError(f"unknown overlay {layer!r}; choose gsnodes or coarse")
    return boundary_png(ids, overlay_scale(ids.shape), colour, width)
