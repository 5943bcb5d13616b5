"""Read TCP's pickled NumPy files without running arbitrary code.

TCP stores ``supervision/%04d.npy`` and ``packed_data.npy`` as ``np.save`` of a Python dict,
i.e. a 0-d object array whose payload is a pickle. ``np.load(allow_pickle=True)`` would execute
whatever that pickle names; here the pickle may only build NumPy arrays, dtypes and scalars
and plain containers and numbers. Anything else is refused with a :class:`DataError` naming
the file.
"""

from __future__ import annotations

import importlib
import io
import pickle
from pathlib import Path
from typing import Any

import numpy as np
from numpy.lib import format as npy_format

from .errors import UNREADABLE_FILE, UNSAFE_PICKLE, DataError

# (module, name) pairs a pickle may name. NumPy 1 writes ``numpy.core.*``, NumPy 2
# ``numpy._core.*``; both resolve to the installed NumPy's object.
_NUMPY_GLOBALS = {
    ("multiarray", "_reconstruct"),
    ("multiarray", "scalar"),
    ("numeric", "_frombuffer"),
}
_NUMPY_MODULES = ("numpy.core", "numpy._core")
# NumPy pickles an array as an empty ``_reconstruct(ndarray, (0,), dtype)`` filled from the bytes
# stored after it, so an honest pickle never asks these constructors for memory it does not carry;
# a hostile one can ask for any amount (a terabyte) in a few bytes
MAX_EMPTY_ALLOCATION = 1 << 20


def _refuse_allocation(nbytes: int, what: str) -> None:
    if nbytes > MAX_EMPTY_ALLOCATION:
        raise pickle.UnpicklingError(f"{what} asks for {nbytes} bytes the file does not hold")


def _reconstruct(subtype: Any, shape: Any, dtype: Any) -> Any:
    try:
        size = int(np.prod(np.asarray(shape, dtype=np.int64).reshape(-1))) if np.size(shape) else 1
        itemsize = np.dtype(dtype).itemsize
    except (TypeError, ValueError, OverflowError) as exc:
        raise pickle.UnpicklingError(f"_reconstruct with shape {shape!r}: {exc}") from None
    _refuse_allocation(size * itemsize, f"an array of shape {shape!r}")
    return _numpy_global("numpy._core.multiarray", "_reconstruct")(subtype, shape, dtype)


def _bytearray(*args: Any) -> bytearray:
    if args and isinstance(args[0], int):  # bytearray(n): n zero bytes
        _refuse_allocation(args[0], "bytearray")
    return bytearray(*args)


_BUILTINS = {
    ("numpy", "ndarray"): np.ndarray,
    ("numpy", "dtype"): np.dtype,
    ("builtins", "set"): set,
    ("builtins", "frozenset"): frozenset,
    ("builtins", "complex"): complex,
    ("builtins", "bytearray"): _bytearray,
    ("collections", "OrderedDict"): __import__("collections").OrderedDict,
}


def _numpy_global(module: str, name: str) -> Any:
    for prefix in _NUMPY_MODULES:
        if module.startswith(prefix + "."):
            sub = module[len(prefix) + 1 :]
            if (sub, name) in _NUMPY_GLOBALS:
                for real in ("numpy._core." + sub, "numpy.core." + sub):
                    try:
                        return getattr(importlib.import_module(real), name)
                    except (ImportError, AttributeError):
                        continue
    return None


def _codecs_encode(text: str, encoding: str = "latin1") -> bytes:
    """Python-2-era pickles spell bytes as ``_codecs.encode(str, 'latin1')``."""
    if not isinstance(text, str) or encoding not in ("latin1", "latin-1"):
        raise pickle.UnpicklingError("_codecs.encode with unexpected arguments")
    return text.encode("latin1")


class _RestrictedUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str) -> Any:
        if (module, name) in _BUILTINS:
            return _BUILTINS[(module, name)]
        if (module, name) == ("_codecs", "encode"):
            return _codecs_encode
        if name == "_reconstruct" and _numpy_global(module, name) is not None:
            return _reconstruct
        found = _numpy_global(module, name)
        if found is not None:
            return found
        raise pickle.UnpicklingError(f"refused global {module}.{name}")


def safe_unpickle(data: bytes | io.BufferedIOBase, path: str | Path) -> Any:
    """Unpickle ``data`` (bytes or a binary file) allowing only NumPy and plain values."""
    stream = io.BytesIO(data) if isinstance(data, (bytes, bytearray)) else data
    try:
        return _RestrictedUnpickler(stream).load()
    except pickle.UnpicklingError as exc:
        raise DataError(path, None, f"unsafe or invalid pickle ({exc}); refused", kind=UNSAFE_PICKLE) from exc
    except (
        EOFError,
        ValueError,
        TypeError,
        AttributeError,
        IndexError,
        KeyError,
        OverflowError,
        MemoryError,
        RecursionError,
    ) as exc:
        raise DataError(path, None, f"unreadable pickle ({type(exc).__name__}: {exc})", kind=UNREADABLE_FILE) from None


def load_npy(path: str | Path) -> Any:
    """``np.load`` for one ``.npy`` file, with object payloads through the restricted unpickler.

    A 0-d object array (``np.save`` of a dict) is returned as the object itself.
    """
    path = Path(path)
    try:
        with path.open("rb") as f:
            version = npy_format.read_magic(f)
            if version == (1, 0):
                shape, fortran, dtype = npy_format.read_array_header_1_0(f)
            else:
                shape, fortran, dtype = npy_format.read_array_header_2_0(f)
            if not dtype.hasobject:
                claimed = int(np.prod(shape, dtype=np.float64)) * dtype.itemsize
                size = path.stat().st_size
                if claimed > size:
                    raise DataError(
                        path,
                        None,
                        f"the header claims {claimed} bytes of data, the file holds {size}",
                        kind=UNREADABLE_FILE,
                    )
                f.seek(0)
                return npy_format.read_array(f, allow_pickle=False)
            array = safe_unpickle(f, path)
    except FileNotFoundError:
        raise
    except DataError:
        raise
    except (OSError, ValueError, EOFError, MemoryError) as exc:
        raise DataError(path, None, f"not a readable .npy file ({exc})", kind=UNREADABLE_FILE) from exc
    if not isinstance(array, np.ndarray):
        raise DataError(path, None, f"pickle payload is {type(array).__name__}, not an array", kind=UNREADABLE_FILE)
    if array.ndim == 0 and array.dtype.hasobject:
        return array.item()
    return array
