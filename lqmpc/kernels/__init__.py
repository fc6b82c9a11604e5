"""Every numba kernel of the package, each with its numpy twin (one switch: :mod:`._numba`)."""
