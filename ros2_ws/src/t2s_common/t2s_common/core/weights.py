"""Weight messages (docs/interfaces.md), ROS-free: one parameter set of ``theta`` with its header.

:class:`WeightSet` describes a message completely; the learner node only converts
:meth:`WeightSet.layout_dims` and ``data`` to ``std_msgs/Float32MultiArray``, and
:func:`validate_weight_set` checks a received set against the controller's network.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from t2s_common.core.network import SET_NAMES, NetworkSpec, _numel

#: Magic first field of a weight message header label.
HEADER_MAGIC = 't2s_weights'


@dataclass(frozen=True)
class WeightHeader:
    """Parsed ``layout.dim[0].label`` of a weight message."""

    set_name: str
    version: int
    step: int
    method: str
    arch: str


def _check_header_fields(set_name: str, version: int, step: int, method: str, arch: str) -> None:
    if set_name not in SET_NAMES:
        raise ValueError(f'weight set name must be one of {SET_NAMES}, got {set_name!r}')
    for name, value in (('version', version), ('step', step)):
        if isinstance(value, bool) or int(value) != value:
            raise ValueError(f'weight set {name} must be an integer, got {value!r}')
    if version < 0:
        raise ValueError(f'weight set version must be >= 0, got {version}')
    if step < -1:
        raise ValueError(f'weight set step must be >= -1 (-1 = initial weights), got {step}')
    for name, value in (('method', method), ('arch', arch)):
        if not isinstance(value, str) or not value or any(c in value for c in ';=: \n'):
            raise ValueError(f'weight set {name} must be a non-empty string without ";=: ", got {value!r}')


def encode_header(set_name: str, version: int, step: int, method: str, arch: str) -> str:
    """``"t2s_weights;set=<fast|slow>;version=<int>;step=<int>;method=<name>;arch=<hash>"``."""
    _check_header_fields(set_name, version, step, method, arch)
    return (f'{HEADER_MAGIC};set={set_name};version={int(version)};step={int(step)};'
            f'method={method};arch={arch}')


def parse_header(label: str) -> WeightHeader:
    """Inverse of :func:`encode_header`; raises ``ValueError`` for anything else."""
    fields = label.split(';')
    if not fields or fields[0] != HEADER_MAGIC:
        raise ValueError(f'not a weight header (must start with {HEADER_MAGIC!r}): {label!r}')
    values: dict[str, str] = {}
    for item in fields[1:]:
        key, sep, value = item.partition('=')
        if not sep or key in values:
            raise ValueError(f'malformed or duplicate field {item!r} in weight header {label!r}')
        values[key] = value
    keys = ('set', 'version', 'step', 'method', 'arch')
    if set(values) != set(keys):
        raise ValueError(f'weight header must have exactly the fields {keys}, got {tuple(values)}: {label!r}')
    try:
        version, step = int(values['version']), int(values['step'])
    except ValueError:
        raise ValueError(f'version and step must be integers in weight header {label!r}') from None
    _check_header_fields(values['set'], version, step, values['method'], values['arch'])
    return WeightHeader(values['set'], version, step, values['method'], values['arch'])


def encode_tensor_label(name: str, shape: Sequence[int]) -> str:
    """``"<name>:<rows>x<cols>"`` (matrices) or ``"<name>:<n>"`` (vectors)."""
    return f"{name}:{'x'.join(str(int(s)) for s in shape)}"


def parse_tensor_label(label: str) -> tuple[str, tuple[int, ...]]:
    """Inverse of :func:`encode_tensor_label`."""
    name, sep, dims = label.rpartition(':')
    try:
        shape = tuple(int(s) for s in dims.split('x'))
    except ValueError:
        shape = ()
    if not sep or not name or not shape or any(s < 1 for s in shape):
        raise ValueError(f'malformed tensor label {label!r} (expected "<name>:<rows>x<cols>" or "<name>:<n>")')
    return name, shape


@dataclass(frozen=True, eq=False)
class WeightSet:
    """One parameter set as it travels from the learner to the controller.

    ``data`` is stored as a read-only contiguous float32 copy.
    """

    set_name: str
    """'fast' or 'slow'."""
    version: int
    """Per-set counter, 0 for the initial network."""
    step: int
    """Index i of the last sample the update was trained on (-1 for the initial network); the
    controller uses it from control step i + 1 on."""
    method: str
    """Method name (methods.yaml)."""
    arch: str
    """:meth:`NetworkSpec.arch_hash` of the network."""
    tensors: tuple[tuple[str, tuple[int, ...]], ...]
    """``(name, shape)`` of each tensor in ``data`` order."""
    data: np.ndarray = field(repr=False)
    """All tensors row-major back to back, float32, shape (sum of sizes,)."""

    def __post_init__(self) -> None:
        object.__setattr__(self, 'tensors', tuple((str(n), tuple(int(s) for s in shape))
                                                  for n, shape in self.tensors))
        data = np.array(self.data, dtype=np.float32, copy=True).reshape(-1)
        data.setflags(write=False)
        object.__setattr__(self, 'data', data)

    @classmethod
    def from_params(cls, spec: NetworkSpec, set_name: str, flat_params: np.ndarray, version: int,
                    step: int, method: str) -> 'WeightSet':
        """Cut ``set_name`` out of a full flat parameter vector (n_params,)."""
        flat_params = np.asarray(flat_params).reshape(-1)
        if flat_params.size != spec.n_params:
            raise ValueError(f'flat parameter vector has {flat_params.size} entries, expected {spec.n_params}')
        return cls(set_name, int(version), int(step), method, spec.arch_hash(),
                   tuple(spec.set_layout(set_name)), flat_params[spec.set_slices()[set_name]])

    @property
    def header(self) -> str:
        """The ``layout.dim[0].label`` string."""
        return encode_header(self.set_name, self.version, self.step, self.method, self.arch)

    def layout_dims(self) -> list[tuple[str, int, int]]:
        """``(label, size, stride)`` of every ``layout.dim`` entry: the header (size = stride =
        number of floats), then one per tensor (size = element count, stride = offset in data).
        """
        dims = [(self.header, int(self.data.size), int(self.data.size))]
        offset = 0
        for name, shape in self.tensors:
            n = _numel(shape)
            dims.append((encode_tensor_label(name, shape), n, offset))
            offset += n
        return dims

    @classmethod
    def from_layout(cls, dims: Sequence[tuple[str, int, int]], data: np.ndarray) -> 'WeightSet':
        """Rebuild a weight set from message ``layout.dim`` entries ``(label, size, stride)`` and data.

        Checks the message's internal consistency (header sizes, tensor offsets and sizes); the
        match with a network is :func:`validate_weight_set`'s job.
        """
        if not dims:
            raise ValueError('weight message has no layout.dim header')
        head = parse_header(dims[0][0])
        data = np.asarray(data, dtype=np.float32).reshape(-1)
        if dims[0][1] != data.size or dims[0][2] != data.size:
            raise ValueError(f'weight header size/stride {dims[0][1]}/{dims[0][2]} != data length {data.size}')
        tensors = []
        offset = 0
        for label, size, stride in dims[1:]:
            name, shape = parse_tensor_label(label)
            if size != _numel(shape) or stride != offset:
                raise ValueError(f'tensor {label!r}: size {size} / offset {stride} inconsistent '
                                 f'(expected {_numel(shape)} / {offset})')
            tensors.append((name, shape))
            offset += size
        if offset != data.size:
            raise ValueError(f'tensors cover {offset} floats but data has {data.size}')
        return cls(head.set_name, head.version, head.step, head.method, head.arch, tuple(tensors), data)


def validate_weight_set(ws: WeightSet, spec: NetworkSpec, expected_method: str | None = None) -> None:
    """Raise ``ValueError`` (with the reason) unless ``ws`` is a usable set of ``spec``'s network.

    Checks set name, arch hash, tensor names and shapes, data size, finiteness, and (if given) the
    method name. Version ordering is the receiver's job.
    """
    if ws.set_name not in SET_NAMES:
        raise ValueError(f'unknown weight set {ws.set_name!r}; expected one of {SET_NAMES}')
    if expected_method is not None and ws.method != expected_method:
        raise ValueError(f'weight set is for method {ws.method!r}, expected {expected_method!r}')
    if ws.arch != spec.arch_hash():
        raise ValueError(f'weight set arch {ws.arch!r} does not match this network ({spec.arch_hash()!r}, {spec})')
    expected = tuple(spec.set_layout(ws.set_name))
    if tuple(ws.tensors) != expected:
        raise ValueError(f'{ws.set_name} weight set tensors {list(ws.tensors)} != expected {list(expected)}')
    n_expected = sum(_numel(shape) for _, shape in expected)
    if ws.data.size != n_expected:
        raise ValueError(f'{ws.set_name} weight set has {ws.data.size} floats, expected {n_expected}')
    if not np.all(np.isfinite(ws.data)):
        bad = int(np.count_nonzero(~np.isfinite(ws.data)))
        raise ValueError(f'{ws.set_name} weight set has {bad} non-finite values')


def insert_weight_set(theta: np.ndarray, ws: WeightSet, spec: NetworkSpec) -> None:
    """Validate ``ws`` and write it into the full parameter vector ``theta`` (n_params,) in place."""
    validate_weight_set(ws, spec)
    if theta.shape != (spec.n_params,):
        raise ValueError(f'theta has shape {theta.shape}, expected ({spec.n_params},)')
    theta[spec.set_slices()[ws.set_name]] = ws.data
