"""Serialized (CDR) messages for the per-step topics, without building rclpy message objects.

rclpy publishes a message by converting the Python object field by field to its C form and then
serializing it, and it takes one by the reverse: ~40 us for an Odometry here, ~60 us for a
15-entry DiagnosticArray, per message, on every control step. The same bytes cost ~2 us with
``struct``. Publishing them (``Publisher.publish(bytes)``) and subscribing raw
(``create_subscription(..., raw=True)``) is the rclpy API for it; every other subscriber (monitor,
recorder, ``ros2 topic echo``) receives the usual message, since the bytes are the same.

* :class:`FixedWire`: a message type whose per-step fields are fixed-size numbers (the strings and
  sequence lengths stay those of a template). The field offsets are not written down: they are
  found by serializing the template with rclpy with two different values in each field, so the
  layout is rclpy's own. The alignment padding (:func:`t2s_common.ros.cdr.cdr_layout`), which
  rmw_fastrtps leaves uninitialised, is written as zeros and ignored when reading, and a message
  is cut to its exact CDR size. :meth:`FixedWire.decode` returns None for bytes that are not of the template's layout
  (another frame id, a non-zero covariance, a wrong-sized effort...): the caller then deserializes
  them with rclpy and converts them as before, so bad input is judged exactly as for a typed
  subscription.
* :func:`encode_diagnostics`: a one-status ``diagnostic_msgs/DiagnosticArray`` (strings of any
  length), written field by field in CDR.

``tests/test_wire.py`` checks every encoder byte for byte against ``rclpy.serialization`` (the
padding aside) and that rclpy and rosbags read back the same message.
"""
from __future__ import annotations

import re
import struct
from operator import itemgetter
from typing import Any, Sequence

from rclpy.serialization import deserialize_message, serialize_message

from t2s_common.ros.cdr import cdr_layout, without_padding

#: CDR encapsulation header of little-endian plain CDR (what rmw_fastrtps writes on x86/ARM).
CDR_LE = b'\x00\x01\x00\x00'
_INDEX = re.compile(r'^(\w+)\[(\d+)\]$')   # a path part such as 'effort[1]'
_SENTINEL_BYTES = (b'\x11', b'\x22')


def _set(msg: Any, path: str, value: Any) -> None:
    *parents, last = path.split('.')
    obj = msg
    for part in parents:
        obj = getattr(obj, part)
    m = _INDEX.match(last)
    if m:
        seq = list(getattr(obj, m.group(1)))
        seq[int(m.group(2))] = value
        setattr(obj, m.group(1), seq)
    else:
        setattr(obj, last, value)


class FixedWire:
    """Serialized messages of one type that differ from a template only in fixed-size numbers.

    Args:
        template: a message of the type, with the strings and sequence lengths every message will
            have (e.g. the frame ids; a JointState with two efforts).
        fields: (path, struct code) of each per-step field, e.g. ``('header.stamp.sec', 'i')``,
            ``('pose.pose.position.x', 'd')``, ``('effort[1]', 'd')``; codes ``i``, ``I``, ``d``.

    Raises:
        ValueError: a field whose serialized form is not one contiguous number of its size (a
            string, a sequence length...), or two fields that overlap.
    """

    def __init__(self, template: Any, fields: Sequence[tuple[str, str]]) -> None:
        self.msg_type = type(template)
        self.fields = tuple(fields)
        cdr_size, pads = cdr_layout(template)
        self._base = without_padding(serialize_message(template)[:cdr_size], pads)
        if self._base[:4] != CDR_LE:
            raise ValueError(f'{self.msg_type.__name__}: not little-endian CDR '
                             f'({self._base[:4].hex()})')
        sizes = [struct.calcsize('<' + code) for _, code in self.fields]
        offsets = []
        for (path, code), size in zip(self.fields, sizes):
            images = []
            for byte in _SENTINEL_BYTES:
                msg = deserialize_message(self._base, self.msg_type)
                try:
                    _set(msg, path, struct.unpack('<' + code, byte * size)[0])
                    images.append(serialize_message(msg)[:cdr_size])
                except (AssertionError, TypeError, ValueError, AttributeError, IndexError) as exc:
                    raise ValueError(f'{self.msg_type.__name__}.{path} cannot hold a {code!r} '
                                     f'number: {exc}') from exc
            if any(len(image) != len(self._base) for image in images):
                raise ValueError(f'{self.msg_type.__name__}.{path}: changes the message length')
            diff = [i for i, (a, b) in enumerate(zip(*images)) if a != b and i not in pads]
            if not diff or diff != list(range(diff[0], diff[0] + size)):
                raise ValueError(f'{self.msg_type.__name__}.{path}: not one {size}-byte number')
            offsets.append(diff[0])
        order = sorted(range(len(offsets)), key=offsets.__getitem__)
        # decode: one struct over the whole span ('x' skips); encode: one struct per run of
        # adjacent fields (packing 'x' would write zeros over the template's bytes)
        fmt, cursor = '<', offsets[order[0]]
        self._start = cursor
        runs: list[list[int]] = []
        for i in order:
            gap = offsets[i] - cursor
            if gap < 0:
                raise ValueError(f'{self.msg_type.__name__}: fields {self.fields} overlap')
            fmt += ('x' * gap) + self.fields[i][1]
            if gap or not runs:
                runs.append([])
            runs[-1].append(i)
            cursor = offsets[i] + sizes[i]
        # itemgetter of one index returns the value itself: wrap it in a tuple
        self._runs = [(offsets[run[0]],
                       struct.Struct('<' + ''.join(self.fields[i][1] for i in run)).pack_into,
                       itemgetter(*run) if len(run) > 1 else (lambda values, k=run[0]: (values[k],)))
                      for run in runs]
        self._struct = struct.Struct(fmt)
        self._inverse = sorted(range(len(order)), key=order.__getitem__)
        # the bytes outside the fields and the padding must equal the template's for decode's
        # fast path
        covered = set(pads)
        for off, size in zip(offsets, sizes):
            covered.update(range(off, off + size))
        self._constant: list[tuple[int, int]] = []
        start = None
        for i in range(len(self._base) + 1):
            inside = i < len(self._base) and i not in covered
            if inside and start is None:
                start = i
            elif not inside and start is not None:
                self._constant.append((start, i))
                start = None
        self._constant_bytes = [self._base[a:b] for a, b in self._constant]

    def encode(self, *values: float | int) -> bytes:
        """Serialized message with ``values`` in the order of ``fields``."""
        buf = bytearray(self._base)
        for offset, pack_into, pick in self._runs:
            pack_into(buf, offset, *pick(values))
        return bytes(buf)

    def decode(self, data: bytes) -> tuple | None:
        """The fields' values (order of ``fields``) of serialized ``data``, or None if ``data`` is
        not of the template's layout (then deserialize it with rclpy).
        """
        if len(data) != len(self._base):
            return None
        for (a, b), const in zip(self._constant, self._constant_bytes):
            if data[a:b] != const:
                return None
        raw = self._struct.unpack_from(data, self._start)
        return tuple(raw[i] for i in self._inverse)


def _cdr_string(out: bytearray, text: str) -> None:
    """Append a CDR string (4-aligned uint32 length with the NUL, the bytes, the NUL)."""
    pad = -len(out) % 4
    if pad:
        out += b'\x00' * pad
    data = text.encode('utf-8')
    out += struct.pack('<I', len(data) + 1)
    out += data
    out += b'\x00'


def encode_diagnostics(name: str, values: dict[str, str], sec: int, nanosec: int, level: int = 0,
                       message: str = '', hardware_id: str = '', frame_id: str = '') -> bytes:
    """Serialized ``diagnostic_msgs/DiagnosticArray`` with one status (values already strings).

    CDR aligns each number to its size, counted from the end of the 4-byte encapsulation header;
    the largest here is 4 bytes, so aligning on ``len(out)`` (header included) is the same.
    """
    out = bytearray(CDR_LE)
    out += struct.pack('<iI', sec, nanosec)
    _cdr_string(out, frame_id)
    pad = -len(out) % 4
    out += b'\x00' * pad
    out += struct.pack('<I', 1)               # status[] length
    out += struct.pack('<B', level)           # byte level
    _cdr_string(out, name)
    _cdr_string(out, message)
    _cdr_string(out, hardware_id)
    pad = -len(out) % 4
    out += b'\x00' * pad
    out += struct.pack('<I', len(values))     # values[] length
    for key, value in values.items():
        _cdr_string(out, key)
        _cdr_string(out, value)
    return bytes(out)
