"""Finding a package's ``config/`` directory in a source, editable or colcon install."""
from __future__ import annotations

from pathlib import Path

import yaml

#: libyaml's parser where PyYAML has it (the same objects, a ninth of the time: docs/performance.md):
#: every node and every run reads methods.yaml once per method it loads.
_LOADER = getattr(yaml, 'CSafeLoader', yaml.SafeLoader)


def load_yaml(stream):
    """``yaml.safe_load`` of ``stream`` (text or a file), with libyaml where it is installed."""
    return yaml.load(stream, Loader=_LOADER)  # noqa: S506 - a safe loader


def config_dir(package: str, module_file: str) -> Path:
    """The ``config/`` directory of ``package``.

    Tries the ament index (colcon install: ``share/<package>/config``), then the source tree next to
    the package's Python directory (``module_file`` is any module of the package).
    """
    try:
        from ament_index_python.packages import get_package_share_directory
        share = Path(get_package_share_directory(package)) / 'config'
        if share.is_dir():
            return share
    except Exception:  # noqa: BLE001 - not installed through the ament index
        pass
    here = Path(module_file).resolve()
    for parent in here.parents:
        candidate = parent / 'config'
        if (parent / 'package.xml').is_file() and candidate.is_dir():
            return candidate
    raise FileNotFoundError(f'no config/ directory found for package {package!r}')


def node_parameters(package: str, module_file: str, node_name: str) -> dict:
    """The ``<node_name>: ros__parameters:`` mapping of ``config/<node_name>.yaml``."""
    path = config_dir(package, module_file) / f'{node_name}.yaml'
    with open(path, encoding='utf-8') as fh:
        data = load_yaml(fh) or {}
    return dict(data.get(node_name, {}).get('ros__parameters', {}))
