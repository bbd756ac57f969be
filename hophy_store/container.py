"""The byte container of snapshots and change sets: a JSON header plus Arrow IPC tables.

Layout (little-endian)::

    magic (8 bytes) | version u32 | header length u32 | header (UTF-8 JSON)
    then per table, named:   name length u32 | stream length u64 | name | Arrow IPC stream
                 or unnamed: stream length u64 | Arrow IPC stream

A :class:`ContainerFormat` names one use of it (magic, version, named or ordered tables and
the words its errors use); :func:`encode_container` and :func:`decode_container` read and write
it.  Malformed bytes raise :class:`~hophy_store.errors.InputError`.
"""

from __future__ import annotations

import io
import json
import struct
from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import pyarrow as pa
import pyarrow.ipc as ipc

from .errors import InputError

__all__ = ["ContainerFormat", "decode_container", "encode_container"]

_PREAMBLE = struct.Struct("<II")  # version, header length (after the 8-byte magic)
_NAMED = struct.Struct("<IQ")  # name length, stream length
_UNNAMED = struct.Struct("<Q")  # stream length
_HEAD = 8 + _PREAMBLE.size
#: What a malformed container may raise while it is read (all reported as InputError).
DECODE_ERRORS = (struct.error, ValueError, pa.ArrowException, UnicodeDecodeError)


@dataclass(frozen=True)
class ContainerFormat:
    """One payload kind carried in the container.

    ``named``: tables carry their names (read back as a dict, in any number) rather than
    coming in a fixed order.  ``what`` names the payload in errors, ``version_words`` and
    ``upgrade`` word the version error (``"<version_words> 3 is not 2; <upgrade>"``),
    ``magic_words`` and ``tables_words`` the bad-magic and truncation errors.
    """

    magic: bytes
    version: int
    what: str
    named: bool
    version_words: str
    upgrade: str = "upgrade hophy"
    magic_words: str = "bad magic"
    tables_words: str = "tables"
    sort_keys: bool = False

    def __post_init__(self) -> None:
        if len(self.magic) != 8:
            raise ValueError(f"container magic must be 8 bytes, got {self.magic!r}")


def _ipc_bytes(table: pa.Table) -> pa.Buffer:
    sink = pa.BufferOutputStream()
    with ipc.new_stream(sink, table.schema) as writer:
        writer.write_table(table)
    return sink.getvalue()


def encode_container(fmt: ContainerFormat, header: Mapping[str, Any],
                     tables: Mapping[str, pa.Table] | Sequence[pa.Table]) -> bytes:
    """``header`` as JSON and ``tables`` as Arrow IPC streams, in ``fmt``'s container.

    ``tables`` is a mapping (name -> table) for a named format, a sequence otherwise.
    """
    head = json.dumps(header, sort_keys=fmt.sort_keys).encode()
    out = io.BytesIO()
    out.write(fmt.magic + _PREAMBLE.pack(fmt.version, len(head)) + head)
    if fmt.named:
        assert isinstance(tables, Mapping), "a named container takes a mapping of tables"
        for name, table in tables.items():
            buf = _ipc_bytes(table)
            nb = name.encode()
            out.write(_NAMED.pack(len(nb), buf.size) + nb)
            out.write(buf)
    else:
        assert not isinstance(tables, Mapping), "an unnamed container takes a sequence of tables"
        for table in tables:
            buf = _ipc_bytes(table)
            out.write(_UNNAMED.pack(buf.size))
            out.write(buf)
    return out.getvalue()


def decode_container(fmt: ContainerFormat, data: bytes | bytearray | memoryview, *,
                     count: int | None = None) -> tuple[Any, dict[str, pa.Table] | list[pa.Table]]:
    """``(header, tables)`` from bytes written by :func:`encode_container` with ``fmt``.

    Named formats give a dict and read tables up to the end; unnamed ones give a list of
    exactly ``count`` tables and refuse trailing bytes.  Raises :class:`InputError`.
    """
    mv = memoryview(data)
    what = fmt.what
    try:
        if bytes(mv[:8]) != fmt.magic:
            raise InputError(f"not a HOPHY {what} ({fmt.magic_words})")
        version, hlen = _PREAMBLE.unpack_from(mv, 8)
        if version != fmt.version:
            raise InputError(f"{fmt.version_words} {version} is not {fmt.version}; {fmt.upgrade}")
        pos = _HEAD
        if pos + hlen > len(mv):
            raise InputError(f"{what} is truncated (metadata)")
        header = json.loads(bytes(mv[pos:pos + hlen]))
        pos += hlen
        named: dict[str, pa.Table] = {}
        ordered: list[pa.Table] = []
        while (pos < len(mv)) if fmt.named else (len(ordered) < (count or 0)):
            if fmt.named:
                nlen, blen = _NAMED.unpack_from(mv, pos)
                pos += _NAMED.size
                name = bytes(mv[pos:pos + nlen]).decode()
                pos += nlen
            else:
                (blen,) = _UNNAMED.unpack_from(mv, pos)
                pos += _UNNAMED.size
            if pos + blen > len(mv):
                raise InputError(f"{what} is truncated ({fmt.tables_words})")
            table = ipc.open_stream(pa.py_buffer(mv[pos:pos + blen])).read_all()
            pos += blen
            if fmt.named:
                named[name] = table
            else:
                ordered.append(table)
        if pos != len(mv):
            raise InputError(f"{what} has {len(mv) - pos} trailing bytes")
    except InputError:
        raise
    except DECODE_ERRORS as exc:
        raise InputError(f"malformed {what}: {exc}") from None
    return header, (named if fmt.named else ordered)
