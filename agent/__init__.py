"""swarm-agent: the decentralised formation-flight agent."""

from agent import _blas  # noqa: F401  (first: before anything imports numpy)
