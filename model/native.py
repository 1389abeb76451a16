"""C kernels built by `pip install` (optional ext-modules in pyproject.toml) and called through ctypes.

Each shared object carries an empty Python module stub, so the package finds it where the
install put it; where no C compiler was found it is missing and the callers run their numpy
or torch code instead. Every exported function returns an int64 status (negative: an error).
"""

from __future__ import annotations

import ctypes
import importlib
from collections.abc import Mapping, Sequence
from functools import cached_property

POINTER = ctypes.c_void_p
COUNT = ctypes.c_int64


class NativeLibrary:
    """The shared object of stub module `module` (its full name), its functions typed on first use."""

    def __init__(self, module: str, signatures: Mapping[str, Sequence[type]], not_built: str):
        self.module, self.signatures, self.not_built = module, signatures, not_built

    @cached_property
    def library(self) -> ctypes.CDLL | None:
        """The library, or None where it was not built."""
        try:
            stub = importlib.import_module(self.module)
        except ImportError:
            return None
        lib = ctypes.CDLL(stub.__file__)
        for name, argtypes in self.signatures.items():
            function = getattr(lib, name)
            function.restype, function.argtypes = COUNT, list(argtypes)
        return lib

    def loaded(self) -> ctypes.CDLL:
        """The library; RuntimeError saying how to build it where it was not built."""
        if self.library is None:
            raise RuntimeError(self.not_built)
        return self.library
