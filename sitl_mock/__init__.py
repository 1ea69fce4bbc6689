"""sitl-mock: the built-in mock autopilot."""

from agent import _blas  # noqa: F401  (one BLAS thread, before numpy is imported)
