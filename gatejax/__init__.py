"""gatejax: GateNet gate perception as pure JAX/Flax functions.

The modules of this package are the functional core (no file I/O, no printing), except
``gatejax.data``, the one sub-package that reads and writes datasets on disk.
"""

__version__ = "0.1.0"
