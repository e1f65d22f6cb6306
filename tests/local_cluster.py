"""The Ray backend tests' cluster: :class:`t2s_tools.experiments.throughput.LocalCluster` (several
``ray start`` nodes on this machine in a private network namespace with only the loopback
interface), with what the tests look at to check that nothing else can reach it.
"""
from __future__ import annotations

import subprocess

from t2s_tools.experiments import throughput


class LocalCluster(throughput.LocalCluster):
    """``n_nodes`` Ray nodes of ``cpus`` CPUs each in a private network namespace; also its
    interfaces and listening sockets (``ip`` and ``ss``, iproute2).
    """

    def interfaces(self) -> list[str]:
        """Network interfaces inside the namespace (only ``lo``)."""
        text = subprocess.run(self.command(['ip', '-o', 'link']), capture_output=True, text=True,
                              check=True).stdout
        return [line.split(':')[1].strip() for line in text.splitlines() if ':' in line]

    def listening(self) -> list[str]:
        """Local addresses of the TCP sockets listening inside the namespace."""
        text = subprocess.run(self.command(['ss', '-Hltn']), capture_output=True, text=True,
                              check=True).stdout
        return [line.split()[3] for line in text.splitlines() if line.strip()]
