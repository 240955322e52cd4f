"""A 2-node Ray cluster on this machine (``ray.cluster_utils.Cluster``: a head and a worker node,
1 CPU each, each with its own raylet), for drivers that connect to it as ``ray job submit``'s
jobs share one cluster.

    python tests/two_node_cluster.py

prints the cluster's address on its first line, then holds the cluster until stdin closes. The
tests run it as a subprocess: its cluster must not meet the test session's local Ray.
"""

import signal
import sys

from ray.cluster_utils import Cluster


def main() -> None:
    cluster = Cluster(initialize_head=True, connect=False, head_node_args={"num_cpus": 1})
    # a test that is itself stopped terminates this script: the cluster's processes go with it
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
    try:
        cluster.add_node(num_cpus=1)
        cluster.wait_for_nodes()
        print(cluster.address, flush=True)
        sys.stdin.read()  # until the test closes it
    finally:
        cluster.shutdown()


if __name__ == "__main__":
    main()
