"""Full ``ros2msg`` message definitions, as rosbag2 stores them in MCAP schemas (ROS-free).

A rosbag2 MCAP schema for ``pkg/msg/Type`` holds the installed ``share/pkg/msg/Type.msg`` text
verbatim, then for every nested message type (recursively, each type once, depth first) a
separator line of 80 ``=``, a line ``MSG: pkg/Type`` (short form, no ``/msg/``) and that type's
text. rosbag2's ``LocalMessageDefinitionSource`` keeps the dependencies of one .msg in a sorted
set, so siblings appear in lexicographic order; ``order='first_use'`` gives declaration order
instead (readers such as mcap_ros2 and rosbags accept any order).

The .msg files are looked up under each prefix of ``AMENT_PREFIX_PATH`` (or the ``prefixes``
argument), as ``ament_index`` does.
"""
from __future__ import annotations

import os
from functools import lru_cache
from pathlib import Path
from typing import Iterable, Sequence

#: Separator line rosbag2 writes before each nested definition (without the newline).
SEPARATOR = '=' * 80

#: Primitive .msg field types (no nested definition). ``wstring`` and bounded strings
#: (``string<=N``) are reduced to their base name before the look-up.
PRIMITIVE_TYPES = frozenset({
    'bool', 'byte', 'char', 'float32', 'float64', 'int8', 'uint8', 'int16', 'uint16',
    'int32', 'uint32', 'int64', 'uint64', 'string', 'wstring',
})


class MsgDefinitionNotFound(LookupError):
    """No installed ``share/<pkg>/msg/<Type>.msg`` for a message type."""


def split_type_name(type_name: str) -> tuple[str, str]:
    """Split ``pkg/msg/Type`` or ``pkg/Type`` into ``(pkg, Type)``.

    Raises:
        ValueError: the name is not of either form, or names a non-message interface.
    """
    parts = type_name.strip().split('/')
    if len(parts) == 3 and parts[1] == 'msg' and all(parts):
        return parts[0], parts[2]
    if len(parts) == 2 and all(parts):
        return parts[0], parts[1]
    raise ValueError(f'not a message type name (pkg/msg/Type or pkg/Type): {type_name!r}')


def short_name(type_name: str) -> str:
    """``pkg/msg/Type`` -> ``pkg/Type`` (the form used after ``MSG:``)."""
    pkg, name = split_type_name(type_name)
    return f'{pkg}/{name}'


def long_name(type_name: str) -> str:
    """``pkg/Type`` -> ``pkg/msg/Type`` (the form used as MCAP schema name)."""
    pkg, name = split_type_name(type_name)
    return f'{pkg}/msg/{name}'


def ament_prefixes(prefixes: Sequence[str | os.PathLike] | None = None) -> tuple[str, ...]:
    """The install prefixes to search: ``prefixes`` or ``AMENT_PREFIX_PATH`` split on ``:``."""
    if prefixes is None:
        prefixes = [p for p in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep) if p]
    return tuple(str(p) for p in prefixes)


@lru_cache(maxsize=None)
def _find(pkg: str, name: str, prefixes: tuple[str, ...]) -> Path:
    for prefix in prefixes:
        candidate = Path(prefix) / 'share' / pkg / 'msg' / f'{name}.msg'
        if candidate.is_file():
            return candidate
    raise MsgDefinitionNotFound(
        f'no share/{pkg}/msg/{name}.msg under AMENT_PREFIX_PATH={os.pathsep.join(prefixes)!r}')


def find_msg_file(type_name: str, prefixes: Sequence[str | os.PathLike] | None = None) -> Path:
    """Path of the installed .msg file of ``type_name`` (first prefix that has it)."""
    pkg, name = split_type_name(type_name)
    return _find(pkg, name, ament_prefixes(prefixes))


def msg_text(type_name: str, prefixes: Sequence[str | os.PathLike] | None = None) -> str:
    """The verbatim text of the installed .msg file of ``type_name``."""
    return find_msg_file(type_name, prefixes).read_text(encoding='utf-8')


def field_base_type(type_token: str) -> str:
    """Strip array (``[]``, ``[N]``, ``[<=N]``) and string bounds (``<=N``) from a field type."""
    base = type_token.split('[', 1)[0]
    return base.split('<=', 1)[0]


def dependencies(text: str, package: str) -> list[str]:
    """Nested message types used by the fields of one .msg text, short form, first-use order.

    Comment lines, constants of primitive type and primitive fields (with any array or bound
    suffix) are skipped; a type without a package (``Pose``) belongs to ``package``; the
    ``pkg/msg/Type`` spelling is normalised to ``pkg/Type``.
    """
    found: list[str] = []
    for raw in text.splitlines():
        line = raw.strip()
        if not line or line.startswith('#'):
            continue
        base = field_base_type(line.split()[0])
        if base in PRIMITIVE_TYPES:
            continue
        dep = short_name(base) if '/' in base else f'{package}/{base}'
        if dep not in found:
            found.append(dep)
    return found


def _ordered(deps: Iterable[str], order: str) -> list[str]:
    if order == 'rosbag2':
        return sorted(set(deps))
    if order == 'first_use':
        return list(deps)
    raise ValueError(f"order must be 'rosbag2' or 'first_use', got {order!r}")


def schema_text(type_name: str, prefixes: Sequence[str | os.PathLike] | None = None,
                order: str = 'rosbag2') -> str:
    """The complete ``ros2msg`` definition of ``type_name`` in rosbag2's concatenated format.

    Args:
        type_name: ``pkg/msg/Type`` or ``pkg/Type``.
        prefixes: install prefixes to search; default ``AMENT_PREFIX_PATH``.
        order: ``'rosbag2'`` (dependencies of each definition in sorted order, byte-identical to
            ``ros2 bag record``) or ``'first_use'`` (declaration order).

    Raises:
        MsgDefinitionNotFound: the type or one of its nested types is not installed.
    """
    pref = ament_prefixes(prefixes)
    seen: set[str] = set()

    def expand(name: str, depth: int) -> str:
        if depth > 50:
            raise RecursionError(f'message definition of {type_name} nests deeper than 50 levels')
        pkg, _ = split_type_name(name)
        text = msg_text(name, pref)
        out = [text]
        for dep in _ordered(dependencies(text, pkg), order):
            if dep in seen:
                continue
            seen.add(dep)
            out.append(f'\n{SEPARATOR}\nMSG: {dep}\n')
            out.append(expand(dep, depth + 1))
        return ''.join(out)

    return expand(short_name(type_name), 0)


def split_schema(text: str) -> dict[str, str]:
    """Inverse of :func:`schema_text`: ``{'<root>': root text, 'pkg/Type': text, ...}``.

    Each nested text is returned without the newline that precedes its separator.
    """
    parts: dict[str, str] = {}
    chunks = text.split(f'\n{SEPARATOR}\n')
    parts['<root>'] = chunks[0]
    for chunk in chunks[1:]:
        header, _, body = chunk.partition('\n')
        if not header.startswith('MSG: '):
            raise ValueError(f'malformed separator block: {header!r}')
        parts[header[len('MSG: '):].strip()] = body
    return parts


__all__ = [
    'MsgDefinitionNotFound', 'PRIMITIVE_TYPES', 'SEPARATOR', 'ament_prefixes', 'dependencies',
    'field_base_type', 'find_msg_file', 'long_name', 'msg_text', 'schema_text', 'short_name',
    'split_schema', 'split_type_name',
]
