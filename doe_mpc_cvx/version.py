"""The package's version and the version of its cached results (layer 0: imports nothing of the package)."""

__version__ = "0.1.0"

#: Bump when a code change alters the numbers of a run with the same configuration: cached points are keyed by
#: ``(CACHE_VERSION, package version, resolved configuration)`` and are recomputed after a bump.
CACHE_VERSION = 3  # 3: FFT responses and the exact chain-LP ceiling (validation numbers moved by <= 4e-6)
