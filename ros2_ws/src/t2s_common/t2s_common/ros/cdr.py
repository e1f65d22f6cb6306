"""Exact CDR (XCDR1) layout of a generated ROS message: its length and its alignment padding.

``rclpy.serialization.serialize_message`` with rmw_fastrtps returns Fast-CDR's *estimated* (upper
bound) length, so its result can end in up to ~8 uninitialised bytes (a JointState: 8), and it
leaves the alignment padding inside the message uninitialised as well; messages taken from the
middleware are exact. Strict readers (``rosbags``) reject the trailing bytes, so whoever writes
serialized messages cuts them to :func:`cdr_serialized_size` (synthetic logs in
``t2s_tools.bag.writer``, the per-step wire forms in :mod:`t2s_common.ros.wire`), and compares
them without the padding of :func:`cdr_layout`.

Pure Python over ``get_fields_and_field_types()``; no ROS import.
"""
from __future__ import annotations

import re
from typing import Any

#: Size in bytes (= CDR alignment) of the primitive IDL types named by
#: ``get_fields_and_field_types()``.
_CDR_PRIMITIVE_SIZE = {
    'boolean': 1, 'octet': 1, 'char': 1, 'int8': 1, 'uint8': 1,
    'int16': 2, 'uint16': 2, 'wchar': 2,
    'int32': 4, 'uint32': 4, 'float': 4,
    'int64': 8, 'uint64': 8, 'double': 8,
}
_FIXED_ARRAY = re.compile(r'^(?P<inner>.+)\[(?P<n>\d+)\]$')


def _align(offset: int, size: int, pads: set[int] | None) -> int:
    end = (offset + size - 1) // size * size
    if pads is not None:   # positions in the bytes, after the 4-byte encapsulation header
        pads.update(range(4 + offset, 4 + end))
    return end


def _value_end(typ: str, value: Any, off: int, pads: set[int] | None) -> int:
    typ = typ.strip()
    if typ.startswith('sequence<'):
        inner = typ[len('sequence<'):-1].split(',')[0].strip()
        off = _align(off, 4, pads) + 4
        return _items_end(inner, value, off, pads)
    fixed = _FIXED_ARRAY.match(typ)
    if fixed:
        return _items_end(fixed['inner'], value, off, pads)
    if typ.startswith('string'):
        return _align(off, 4, pads) + 4 + len(value.encode('utf-8')) + 1
    if typ.startswith('wstring'):
        raise NotImplementedError('wstring fields are not supported')
    size = _CDR_PRIMITIVE_SIZE.get(typ)
    if size is not None:
        return _align(off, size, pads) + size
    return _struct_end(value, off, pads)


def _items_end(inner: str, items: Any, off: int, pads: set[int] | None) -> int:
    size = _CDR_PRIMITIVE_SIZE.get(inner)
    n = len(items)
    if size is not None:
        return _align(off, size, pads) + size * n if n else off
    for item in items:
        off = _value_end(inner, item, off, pads)
    return off


def _struct_end(msg: Any, off: int, pads: set[int] | None) -> int:
    fields = msg.get_fields_and_field_types()
    if not fields:  # rosidl adds one uint8 to empty structures
        return off + 1
    for name, typ in fields.items():
        off = _value_end(typ, getattr(msg, name), off, pads)
    return off


def cdr_serialized_size(msg: Any) -> int:
    """Exact XCDR1 length (incl. the 4-byte encapsulation header) of a generated ROS message:
    write ``serialize_message(msg)[:cdr_serialized_size(msg)]``.
    """
    return 4 + _struct_end(msg, 0, None)


def cdr_layout(msg: Any) -> tuple[int, set[int]]:
    """(:func:`cdr_serialized_size`, the positions of the alignment padding) of ``msg``, both
    counting the encapsulation header. The padding carries no data and is left uninitialised by
    rmw_fastrtps: two serializations of one message may differ there and nowhere else.
    """
    pads: set[int] = set()
    return 4 + _struct_end(msg, 0, pads), pads


def without_padding(data: bytes, pads: set[int]) -> bytes:
    """``data`` with the bytes at ``pads`` set to zero (to compare serializations)."""
    buf = bytearray(data)
    for i in pads:
        buf[i] = 0
    return bytes(buf)
