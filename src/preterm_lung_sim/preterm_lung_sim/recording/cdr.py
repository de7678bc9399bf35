"""Fixed-layout CDR (little endian) for the patient's messages, packed with numpy.

A message made only of fixed-size primitives, ``builtin_interfaces/Time`` and
``std_msgs/Header`` (with an empty ``frame_id``) has the same byte layout for
every instance, so whole arrays of them can be serialised at once as a numpy
structured array.  :func:`layout` derives that layout from the ``.msg`` text
(:mod:`.definitions`) with the CDR alignment rules (each primitive aligned to
its size, at most 8, relative to the start of the body after the 4-byte
encapsulation header ``00 01 00 00``).

:func:`record_dtype` wraps a layout into a complete MCAP message record
(opcode, length, channel, sequence, log/publish time, encapsulation, body);
:func:`row_dtype` concatenates several records into one row so that, e.g.,
the six messages the patient publishes per sample are written with one
``ndarray.tobytes()``.  Padding bytes are zero (rclpy leaves them
uninitialised; readers ignore them).
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass
from functools import cache

import numpy as np

from .definitions import DefinitionError, message_text, normalize_type
from .mcap_writer import MESSAGE_PREFIX_SIZE

#: CDR little-endian encapsulation header (bytes 00 01 00 00) as a little-endian uint32.
CDR_LE = 0x0100

_PRIMITIVES: dict[str, str] = {
    "bool": "u1",
    "byte": "u1",
    "char": "u1",
    "uint8": "u1",
    "int8": "i1",
    "uint16": "<u2",
    "int16": "<i2",
    "uint32": "<u4",
    "int32": "<i4",
    "float32": "<f4",
    "uint64": "<u8",
    "int64": "<i8",
    "float64": "<f8",
}

#: Empty ``frame_id``: uint32 length 1, then the terminating NUL.
FRAME_ID_LEN = "header.frame_id.len"


class LayoutError(DefinitionError):
    """The message type has no fixed CDR layout (strings, sequences, arrays...)."""


@dataclass(frozen=True)
class Layout:
    """CDR body layout: ``fields`` = (dotted name, numpy format, offset); ``size`` in bytes."""

    msgtype: str
    fields: tuple[tuple[str, str, int], ...]
    size: int

    def names(self) -> list[str]:
        """Dotted field names in order (``header.stamp.sec``, ``breath_index``, ...)."""
        return [name for name, _, _ in self.fields]


TextLookup = Callable[[str], str]


def _fields(msgtype: str, texts: TextLookup) -> list[tuple[str, str]]:
    """(type, name) of the data fields of a ``.msg`` text (constants skipped)."""
    out = []
    for raw in texts(msgtype).splitlines():
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        parts = line.split()
        if len(parts) < 2 or "=" in line:
            continue
        out.append((parts[0], parts[1]))
    return out


def _walk(
    msgtype: str, prefix: str, pos: int, out: list[tuple[str, str, int]], texts: TextLookup
) -> int:
    pkg = normalize_type(msgtype).split("/")[0]
    for ftype, name in _fields(msgtype, texts):
        dotted = f"{prefix}{name}"
        if re.search(r"[\[\]<]", ftype) or ftype in ("string", "wstring"):
            if ftype == "string" and dotted == "header.frame_id":
                pos = (pos + 3) & ~3
                out.append((FRAME_ID_LEN, "<u4", pos))
                pos += 5  # length 1 + NUL
                continue
            raise LayoutError(f"{msgtype}: field {name} ({ftype}) has no fixed CDR layout")
        if ftype in _PRIMITIVES:
            fmt = _PRIMITIVES[ftype]
            size = np.dtype(fmt).itemsize
            align = min(size, 8)
            pos = (pos + align - 1) // align * align
            out.append((dotted, fmt, pos))
            pos += size
        else:
            sub = (
                "std_msgs/msg/Header"
                if ftype == "Header"
                else (normalize_type(ftype) if "/" in ftype else f"{pkg}/msg/{ftype}")
            )
            pos = _walk(sub, dotted + ".", pos, out, texts)
    return pos


@cache
def layout(msgtype: str) -> Layout:
    """Fixed CDR layout of ``msgtype`` (raises :class:`LayoutError` if it has none)."""
    msgtype = normalize_type(msgtype)
    fields: list[tuple[str, str, int]] = []
    size = _walk(msgtype, "", 0, fields, message_text)
    return Layout(msgtype, tuple(fields), size)


def split_schema(name: str, text: str) -> dict[str, str]:
    """A concatenated ``ros2msg`` schema -> {``pkg/msg/Type``: its own text}."""
    parts = re.split(r"^=+\s*$", text, flags=re.MULTILINE)
    out = {normalize_type(name): parts[0]}
    for part in parts[1:]:
        lines = part.strip("\n").splitlines()
        if lines and lines[0].startswith("MSG:"):
            out[normalize_type(lines[0][4:].strip())] = "\n".join(lines[1:])
    return out


@cache
def layout_from_schema(name: str, text: str) -> Layout | None:
    """Fixed layout of a recorded schema (its own definitions), or None if it has none."""
    try:
        texts = split_schema(name, text)

        def lookup(msgtype: str) -> str:
            key = normalize_type(msgtype)
            if key not in texts:
                raise LayoutError(f"schema {name} lacks {key}")
            return texts[key]

        fields: list[tuple[str, str, int]] = []
        size = _walk(normalize_type(name), "", 0, fields, lookup)
        return Layout(normalize_type(name), tuple(fields), size)
    except DefinitionError:
        return None


def body_dtype(lay: Layout) -> np.dtype:
    """Structured dtype of encapsulation + CDR body (``encapsulation`` + dotted field names)."""
    names = ["encapsulation"] + [n for n, _, _ in lay.fields]
    formats = ["<u4"] + [f for _, f, _ in lay.fields]
    offsets = [0] + [4 + o for _, _, o in lay.fields]
    return np.dtype(
        {"names": names, "formats": formats, "offsets": offsets, "itemsize": 4 + lay.size}
    )


def decode_records(data: bytes, offsets: np.ndarray, lay: Layout) -> np.ndarray | None:
    """Decode fixed-layout message records at ``offsets`` of ``data`` in one go.

    Returns a structured array (:func:`body_dtype`), or None when any record
    does not have exactly the fixed size or is not little-endian CDR (the
    caller then decodes those messages one by one).
    """
    size = 4 + lay.size
    buf = np.frombuffer(data, dtype=np.uint8)
    offs = np.asarray(offsets, dtype=np.int64)
    if len(offs) == 0:
        return np.zeros(0, dtype=body_dtype(lay))
    if offs.max() + BODY_OFFSET - 4 + size > len(buf):
        return None
    lengths = buf[offs[:, None] + 1 + np.arange(8)].copy().view("<u8").ravel()
    if np.any(lengths != 22 + size):
        return None
    rows = buf[(offs + MESSAGE_PREFIX_SIZE)[:, None] + np.arange(size)]
    out = np.ascontiguousarray(rows).view(body_dtype(lay)).ravel()
    if np.any((out["encapsulation"] & 0xFFFF) != CDR_LE):  # options bytes may vary
        return None
    return out


#: MCAP message record prefix fields (see :data:`.mcap_writer.MESSAGE_PREFIX`) + encapsulation.
_PREFIX = (
    ("op", "u1", 0),
    ("len", "<u8", 1),
    ("channel", "<u2", 9),
    ("seq", "<u4", 11),
    ("log", "<u8", 15),
    ("pub", "<u8", 23),
    ("encapsulation", "<u4", MESSAGE_PREFIX_SIZE),
)
BODY_OFFSET = MESSAGE_PREFIX_SIZE + 4


def row_dtype(records: list[tuple[str, str]]) -> tuple[np.dtype, dict[str, int]]:
    """Structured dtype of consecutive message records.

    ``records``: (key, msgtype) in order.  Field names are ``key:field``
    (``state:op``, ``state:v_a_ml``, ``state:header.stamp.sec``...).
    Returns the dtype and each record's byte offset within a row.
    """
    names, formats, offsets = [], [], []
    starts: dict[str, int] = {}
    pos = 0
    for key, msgtype in records:
        lay = layout(msgtype)
        starts[key] = pos
        for name, fmt, off in _PREFIX:
            names.append(f"{key}:{name}")
            formats.append(fmt)
            offsets.append(pos + off)
        for name, fmt, off in lay.fields:
            names.append(f"{key}:{name}")
            formats.append(fmt)
            offsets.append(pos + BODY_OFFSET + off)
        pos += BODY_OFFSET + lay.size
    dtype = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": pos})
    return dtype, starts


def fill_prefix(
    rows: np.ndarray, key: str, msgtype: str, channel_id: int, first_seq: int, log_ns: np.ndarray
) -> None:
    """Set the record prefix, encapsulation and empty frame_id of record ``key`` in ``rows``."""
    n = len(rows)
    rows[f"{key}:op"] = 0x05
    rows[f"{key}:len"] = 22 + 4 + layout(msgtype).size
    rows[f"{key}:channel"] = channel_id
    rows[f"{key}:seq"] = np.arange(first_seq, first_seq + n, dtype=np.uint64).astype(np.uint32)
    rows[f"{key}:log"] = log_ns
    rows[f"{key}:pub"] = log_ns
    rows[f"{key}:encapsulation"] = CDR_LE
    if f"{key}:{FRAME_ID_LEN}" in (rows.dtype.names or ()):
        rows[f"{key}:{FRAME_ID_LEN}"] = 1


def fill_stamp(rows: np.ndarray, key: str, field: str, ns: np.ndarray) -> None:
    """Set a ``builtin_interfaces/Time`` field (``header.stamp`` / ``clock``) from ns."""
    rows[f"{key}:{field}.sec"] = ns // 1_000_000_000
    rows[f"{key}:{field}.nanosec"] = ns % 1_000_000_000


def cdr_bytes(rows: np.ndarray, key: str, msgtype: str, i: int = 0) -> bytes:
    """The CDR bytes (encapsulation + body) of record ``key`` in row ``i``."""
    fields = rows.dtype.fields
    assert fields is not None, "rows must be a structured array"
    start = int(fields[f"{key}:op"][1])
    raw = rows[i : i + 1].tobytes()
    return raw[start + MESSAGE_PREFIX_SIZE : start + BODY_OFFSET + layout(msgtype).size]


@cache
def row_dtype_cached(records: tuple[tuple[str, str], ...]) -> tuple[np.dtype, dict[str, int]]:
    """:func:`row_dtype` with caching (records as a tuple of pairs)."""
    return row_dtype(list(records))
