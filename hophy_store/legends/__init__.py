"""Land-cover legends: tables (kept as CSV data) that map a source raster's class codes onto the
8 HOPHY classes.

A legend CSV has the header ``source_code,source_name,hophy_class``; lines starting with ``#``
are comments.  ``hophy_class`` is one of :data:`hophy_store.terrain.HOPHY_CLASSES`, ``none``
(the code means no data: the cell becomes invalid) or ``default`` (the code takes the
``default_class`` given when the legend is applied, e.g. "not glacier" in a glacier mask).

Built-in legends (``hophy_store/legends/*.csv``): ``nlcd``, ``nalcms``, ``worldcover``,
``nlcd8`` (8-class generalized NLCD), ``hophy8`` (identity on HOPHY codes 1..8) and
``rgi_glacier`` (0 = default class, 1 = water_snow).  Any other CSV path in the same format
works wherever a legend name does.
"""

from __future__ import annotations

import csv
import hashlib
import io
import os
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Iterable

import numpy as np

from ..errors import InputError, NotFoundError, RasterError
from ..terrain import CLASS_CODE, HOPHY_CLASSES

__all__ = ["Legend", "list_legends", "load_legend", "apply_legend", "NONE", "DEFAULT"]

#: ``hophy_class`` value marking a no-data code.
NONE: str = "none"
#: ``hophy_class`` value standing for the caller's ``default_class``.
DEFAULT: str = "default"
_DEFAULT_CODE: int = 255  # placeholder in Legend.hophy until resolved
_HEADER: tuple[str, str, str] = ("source_code", "source_name", "hophy_class")
_MAX_LISTED: int = 20


@dataclass(frozen=True, eq=False)
class Legend:
    """One legend table.

    - ``codes``: int64 source codes, sorted, unique
    - ``names``: source class name per code
    - ``hophy``: uint8 HOPHY code per source code (0 = no data, 255 = the default class)
    - ``sha256``: digest of the CSV text, recorded in provenance
    """

    name: str
    codes: np.ndarray
    names: tuple[str, ...]
    hophy: np.ndarray
    sha256: str

    @property
    def needs_default(self) -> bool:
        """True if some code maps to the caller's default class."""
        return bool((self.hophy == _DEFAULT_CODE).any())

    def mapping(self) -> dict[int, str]:
        """Source code -> HOPHY class name (``none`` / ``default`` kept as such)."""
        return {int(c): _class_name(int(h)) for c, h in zip(self.codes, self.hophy)}


def _class_name(h: int) -> str:
    if h == 0:
        return NONE
    if h == _DEFAULT_CODE:
        return DEFAULT
    return HOPHY_CLASSES[h - 1]


def list_legends() -> list[str]:
    """Names of the built-in legends."""
    root = resources.files(__name__)
    return sorted(p.name[:-4] for p in root.iterdir() if p.name.endswith(".csv"))


def load_legend(name_or_path: str | os.PathLike[str]) -> Legend:
    """A built-in legend by name (``"nlcd"``) or a legend CSV file by path.

    Raises NotFoundError for an unknown name that is not an existing file, InputError for a
    malformed table (the message names the file and line).
    """
    key = os.fspath(name_or_path)
    builtin = resources.files(__name__).joinpath(f"{key.lower()}.csv")
    if "/" not in key and "\\" not in key and builtin.is_file():
        return _parse_legend(builtin.read_text(encoding="utf-8"), key.lower(), f"legend {key!r}")
    path = Path(key)
    if path.is_file():
        try:
            text = path.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            raise InputError(f"cannot read legend CSV {path}: {exc}") from exc
        return _parse_legend(text, str(path), str(path))
    raise NotFoundError(
        f"unknown legend {key!r}: built-in legends are {list_legends()}; or give the path of a "
        f"CSV with columns {','.join(_HEADER)}"
    )


def _parse_legend(text: str, name: str, where: str) -> Legend:
    lines = [ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    rows = list(csv.reader(io.StringIO("\n".join(lines))))
    if not rows or tuple(c.strip().lower() for c in rows[0]) != _HEADER:
        raise InputError(f"{where}: first non-comment line must be the header {','.join(_HEADER)}")
    codes: list[int] = []
    names: list[str] = []
    hophy: list[int] = []
    for i, row in enumerate(rows[1:], start=2):
        if len(row) != 3:
            raise InputError(f"{where}: data row {i} needs 3 fields, got {row!r}")
        code_s, src_name, cls = (c.strip() for c in row)
        try:
            code = int(code_s)
        except ValueError:
            raise InputError(f"{where}: data row {i}: source_code {code_s!r} is not an integer") from None
        cls_l = cls.lower()
        if cls_l == NONE:
            h = 0
        elif cls_l == DEFAULT:
            h = _DEFAULT_CODE
        elif cls_l in CLASS_CODE:
            h = CLASS_CODE[cls_l]
        else:
            raise InputError(
                f"{where}: data row {i}: unknown hophy_class {cls!r}; use one of "
                f"{list(HOPHY_CLASSES)}, {NONE!r} or {DEFAULT!r}"
            )
        if code in codes:
            raise InputError(f"{where}: source_code {code} appears twice")
        codes.append(code)
        names.append(src_name)
        hophy.append(h)
    if not codes:
        raise InputError(f"{where}: the legend has no rows")
    order = np.argsort(codes)
    return Legend(
        name=name,
        codes=np.asarray(codes, dtype=np.int64)[order],
        names=tuple(names[i] for i in order),
        hophy=np.asarray(hophy, dtype=np.uint8)[order],
        sha256=hashlib.sha256(text.encode("utf-8")).hexdigest(),
    )


def apply_legend(
    codes: np.ndarray,
    legend: Legend | str | os.PathLike[str],
    nodata: float | Iterable[float] | None = None,
    *,
    default_class: str | None = None,
    source: str = "land-cover raster",
) -> np.ndarray:
    """HOPHY class codes (uint8, 0 = invalid) for an array of source class codes.

    ``nodata`` is one value or several (e.g. the file's nodata and an "outside" fill); those
    cells become 0.  Codes the legend maps to ``default`` take ``default_class``.

    Raises RasterError listing every code the legend does not know (with pixel counts) and how
    to fix it; InputError if the legend needs a default class and none is given, or for
    non-integer codes.
    """
    leg = legend if isinstance(legend, Legend) else load_legend(legend)
    arr = np.asarray(codes)
    if arr.dtype.kind == "b":
        arr = arr.view(np.uint8)
    vals = _resolve_default(leg, default_class)
    nod_values = _nodata_values(nodata)
    if arr.dtype.kind in "iub" and arr.size:
        lo, hi = int(arr.min()), int(arr.max())
        if hi - lo < 1 << 24:
            return _apply_dense(arr, lo, hi, leg, vals, nod_values, source)
    nod = _nodata_mask(arr, nod_values)
    ints = _as_integer_codes(arr[~nod], source)
    idx = np.clip(np.searchsorted(leg.codes, ints), 0, leg.codes.size - 1)
    mapped = np.where(leg.codes[idx] == ints, vals[idx], -1)
    if (mapped < 0).any():
        u, counts = np.unique(ints[mapped < 0], return_counts=True)
        _raise_unknown(u, counts, leg, source)
    out = np.zeros(arr.shape, dtype=np.uint8)
    out[~nod] = mapped.astype(np.uint8)
    return out


def _apply_dense(
    arr: np.ndarray,
    lo: int,
    hi: int,
    leg: Legend,
    vals: np.ndarray,
    nod_values: list[float],
    source: str,
) -> np.ndarray:
    """Integer codes through one lookup table over [lo, hi]: a single gather."""
    lut = np.full(hi - lo + 1, -1, dtype=np.int16)
    inside = (leg.codes >= lo) & (leg.codes <= hi)
    lut[leg.codes[inside] - lo] = vals[inside]
    for v in nod_values:
        if float(v).is_integer() and lo <= v <= hi:
            lut[int(v) - lo] = 0
    mapped = lut[np.subtract(arr, lo, dtype=np.int64, casting="unsafe")] if lo else lut[arr]
    if (lut < 0).any():
        unknown = mapped < 0
        if unknown.any():
            u, counts = np.unique(arr[unknown], return_counts=True)
            _raise_unknown(u, counts, leg, source)
    return mapped.astype(np.uint8)


def _nodata_values(nodata: float | Iterable[float] | None) -> list[float]:
    if nodata is None:
        return []
    if np.ndim(nodata) == 0:
        return [float(nodata)]  # type: ignore[arg-type]
    return [float(v) for v in nodata]  # type: ignore[union-attr]


def _nodata_mask(arr: np.ndarray, values: list[float]) -> np.ndarray:
    mask = np.zeros(arr.shape, dtype=bool)
    for v in values:
        mask |= np.isnan(arr) if np.isnan(v) else (arr == v)
    if arr.dtype.kind == "f":
        mask |= ~np.isfinite(arr)
    return mask


def _resolve_default(leg: Legend, default_class: str | None) -> np.ndarray:
    vals = leg.hophy.astype(np.int16)
    if not leg.needs_default:
        return vals
    if default_class is None:
        coded = [int(c) for c, h in zip(leg.codes, leg.hophy) if h == _DEFAULT_CODE]
        raise InputError(
            f"legend {leg.name!r} maps codes {coded} to the default class; pass "
            f"default_class= one of {list(HOPHY_CLASSES)}"
        )
    vals[vals == _DEFAULT_CODE] = class_code(default_class)
    return vals


def class_code(name: str) -> int:
    """HOPHY code 1..8 of a class name; InputError listing the names otherwise."""
    code = CLASS_CODE.get(str(name).lower())
    if code is None:
        raise InputError(f"unknown land-cover class {name!r}; use one of {list(HOPHY_CLASSES)}")
    return code


def _as_integer_codes(data: np.ndarray, source: str) -> np.ndarray:
    if data.dtype.kind in "iub":
        return data.astype(np.int64, copy=False)
    if data.dtype.kind == "f":
        if data.size and not np.array_equal(data, np.round(data)):
            bad = data[data != np.round(data)][:5]
            raise RasterError(
                f"{source}: land-cover codes must be whole numbers, found {bad.tolist()}; "
                "was the raster resampled bilinearly? Resample classes with nearest neighbour"
            )
        return data.astype(np.int64)
    raise RasterError(f"{source}: land-cover codes have unsupported type {data.dtype}")


def _raise_unknown(vals: np.ndarray, counts: np.ndarray, leg: Legend, source: str) -> None:
    listed = ", ".join(f"{int(v)} ({int(c)} px)" for v, c in list(zip(vals, counts))[:_MAX_LISTED])
    more = f" and {len(vals) - _MAX_LISTED} more" if len(vals) > _MAX_LISTED else ""
    raise RasterError(
        f"{source}: {len(vals)} class code(s) not in legend {leg.name!r}: {listed}{more}. "
        f"Fix: choose the legend that matches the raster (built-in: {list_legends()}), declare "
        "the code as the raster's nodata, or pass a legend CSV path "
        f"(columns {','.join(_HEADER)}) that maps these codes (hophy_class 'none' = invalid)"
    )
