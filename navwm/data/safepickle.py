"""A pickle reader that never runs pickle's own machinery: an interpreter of the opcode stream
(`pickletools.genops`) that can only build plain data.

GNM `traj_data.pkl` files come from other people. `pickle.Unpickler` with a `find_class` allow-list
still lets a 224-byte file forge a numpy object dtype over raw bytes through `_reconstruct` and
`dtype` and crash the process at the first `np.asarray` (issue 17), and its C loader allocates
whatever a file asks for. This module reads the opcodes itself and builds only:

    None, bool, int, float, str, bytes, tuple, list, dict (hashable scalar / tuple keys),
    numpy arrays and scalars of a real numeric dtype (bool, int8..64, uint8..64, float16..64)

Arrays are rebuilt from their raw bytes with `np.frombuffer` after the byte count is checked
against the shape and dtype; object, structured, string and complex dtypes are refused. The numpy
reduce paths of numpy 1.x (`numpy.core`) and 2.x (`numpy._core`), protocols 0-5 (in-band buffers),
and protocol 2's `_codecs.encode(str, "latin1")` for raw bytes are understood; every other global,
persistent id, extension code, out-of-band buffer or object-building opcode raises
`UnsafePickleError`. Sizes are bounded: the file, each array (`MAX_ARRAY_BYTES`), and the number
of opcodes; memo references never copy data, so "billion laughs" nesting builds a small graph (the
caller bounds what it expands: `count_elements`).
"""

from __future__ import annotations

import pickletools
from typing import Any

import numpy as np

MAX_FILE_BYTES = 256 * 2**20
MAX_ARRAY_BYTES = 256 * 2**20
MAX_OPS = 5_000_000

_NUMERIC = {"b1", "i1", "i2", "i4", "i8", "u1", "u2", "u4", "u8", "f2", "f4", "f8"}
_NUMPY_MODULES = ("numpy", "numpy.core.multiarray", "numpy._core.multiarray", "numpy.core.numeric", "numpy._core.numeric")
_ALLOWED = {
    ("numpy", "ndarray"): "ndarray",
    ("numpy", "dtype"): "dtype",
    ("numpy.core.multiarray", "_reconstruct"): "reconstruct",
    ("numpy._core.multiarray", "_reconstruct"): "reconstruct",
    ("numpy.core.multiarray", "scalar"): "scalar",
    ("numpy._core.multiarray", "scalar"): "scalar",
    ("numpy.core.numeric", "_frombuffer"): "frombuffer",
    ("numpy._core.numeric", "_frombuffer"): "frombuffer",
    ("_codecs", "encode"): "encode",
}


class SafePickleError(ValueError):
    """Malformed pickle (truncated, wrong types, sizes that do not add up)."""


class RefusedPickleError(SafePickleError):
    """The pickle asks for something this reader never builds (a global, an opcode, a dtype)."""


class _Global:
    __slots__ = ("kind", "name")

    def __init__(self, kind: str, name: str):
        self.kind, self.name = kind, name


class _DtypeStub:
    """`numpy.dtype(code, align, copy)` before its BUILD state (byte order) arrives."""

    __slots__ = ("code", "order")

    def __init__(self, code: str):
        self.code, self.order = code, "="

    def dtype(self) -> np.dtype:
        return np.dtype(self.code).newbyteorder(self.order) if self.order in "<>" else np.dtype(self.code)


class _ArrayStub:
    """`_reconstruct(ndarray, (0,), b"b")` before its BUILD state (shape, dtype, bytes) arrives."""

    __slots__ = ()


_MARK = object()


def _array_from_bytes(raw: Any, dtype: np.dtype, shape: Any, fortran: bool, what: str) -> np.ndarray:
    if isinstance(raw, str):  # protocol 0/1 pickles of numpy arrays store the bytes as a latin-1 str
        raw = raw.encode("latin-1")
    if not isinstance(raw, (bytes, bytearray)):
        raise RefusedPickleError(f"{what}: array data must be raw bytes (object arrays are refused), got {type(raw).__name__}")
    if not isinstance(shape, tuple) or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in shape) or len(shape) > 32:
        raise SafePickleError(f"{what}: array shape must be a tuple of ints >= 0, got {shape!r}")
    n = 1
    for s in shape:
        n *= s
    if n * dtype.itemsize > MAX_ARRAY_BYTES:
        raise SafePickleError(f"{what}: array of shape {shape} ({n * dtype.itemsize} bytes) exceeds {MAX_ARRAY_BYTES} bytes")
    if len(raw) != n * dtype.itemsize:
        raise SafePickleError(f"{what}: {len(raw)} data bytes for an array of shape {shape} and dtype {dtype} ({n * dtype.itemsize} expected)")
    return np.frombuffer(bytes(raw), dtype=dtype).reshape(shape, order="F" if fortran else "C").copy()


def _dtype_of(obj: Any, what: str) -> np.dtype:
    if isinstance(obj, _DtypeStub):
        return obj.dtype()
    raise RefusedPickleError(f"{what}: expected a numpy dtype, got {type(obj).__name__}")


def _hashable(key: Any, what: str) -> Any:
    if key is None or isinstance(key, (bool, int, float, str, bytes)):
        return key
    if isinstance(key, tuple):
        return tuple(_hashable(k, what) for k in key)
    raise SafePickleError(f"{what}: dict key of type {type(key).__name__} is not allowed")


def _call(fn: _Global, args: Any, what: str) -> Any:
    if not isinstance(args, tuple):
        raise SafePickleError(f"{what}: REDUCE arguments must be a tuple")
    if fn.kind == "dtype":
        if not args or not isinstance(args[0], str):
            raise RefusedPickleError(f"{what}: numpy.dtype{args!r} is not a plain numeric dtype")
        code = args[0]
        try:
            d = np.dtype(code)
        except TypeError as e:
            raise RefusedPickleError(f"{what}: unknown dtype {code!r}") from e
        if f"{d.kind}{d.itemsize}" not in _NUMERIC:
            raise RefusedPickleError(f"{what}: dtype {code!r} ({d}) refused: only bool, int, uint and float arrays are read")
        return _DtypeStub(f"{d.kind}{d.itemsize}")
    if fn.kind == "reconstruct":
        if len(args) != 3 or not (isinstance(args[0], _Global) and args[0].kind == "ndarray"):
            raise RefusedPickleError(f"{what}: _reconstruct is only read for numpy.ndarray")
        return _ArrayStub()
    if fn.kind == "scalar":
        if len(args) != 2:
            raise SafePickleError(f"{what}: numpy scalar needs (dtype, bytes)")
        d = _dtype_of(args[0], what)
        return _array_from_bytes(args[1], d, (), False, what)[()]
    if fn.kind == "frombuffer":
        if len(args) != 4 or args[3] not in ("C", "F"):
            raise SafePickleError(f"{what}: _frombuffer needs (buffer, dtype, shape, order)")
        return _array_from_bytes(args[0], _dtype_of(args[1], what), args[2], args[3] == "F", what)
    if fn.kind == "encode":
        if len(args) != 2 or not isinstance(args[0], str) or args[1] not in ("latin1", "latin-1"):
            raise RefusedPickleError(f"{what}: _codecs.encode is only read as encode(str, 'latin1'), got {args[1:]!r}")
        return args[0].encode("latin-1")
    raise RefusedPickleError(f"{what}: {fn.name} cannot be called")


def _build(obj: Any, state: Any, what: str) -> Any:
    if isinstance(obj, _DtypeStub):
        if not isinstance(state, tuple) or len(state) < 5:
            raise SafePickleError(f"{what}: malformed dtype state")
        if state[3] is not None or state[4] is not None:
            raise RefusedPickleError(f"{what}: structured dtypes are refused")
        if state[1] not in ("<", ">", "|", "="):
            raise SafePickleError(f"{what}: dtype byte order {state[1]!r}")
        obj.order = state[1]
        return obj
    if isinstance(obj, _ArrayStub):
        if not isinstance(state, tuple) or len(state) != 5:
            raise SafePickleError(f"{what}: malformed ndarray state")
        _, shape, dt, fortran, raw = state
        return _array_from_bytes(raw, _dtype_of(dt, what), shape, bool(fortran), what)
    raise RefusedPickleError(f"{what}: BUILD on {type(obj).__name__} refused")


def loads(data: bytes, what: str = "pickle") -> Any:
    """The plain-data content of pickle bytes; see the module docstring. `what` names the source
    in errors."""
    if len(data) > MAX_FILE_BYTES:
        raise SafePickleError(f"{what}: {len(data)} bytes is larger than {MAX_FILE_BYTES}")
    stack: list[Any] = []
    memo: dict[int, Any] = {}

    def pop_mark() -> list[Any]:
        for i in range(len(stack) - 1, -1, -1):
            if stack[i] is _MARK:
                items = stack[i + 1 :]
                del stack[i:]
                return items
        raise SafePickleError(f"{what}: MARK missing")

    def pop() -> Any:
        if not stack or stack[-1] is _MARK:
            raise SafePickleError(f"{what}: stack underflow")
        return stack.pop()

    ops = 0
    try:
        for op, arg, _pos in pickletools.genops(data):
            ops += 1
            if ops > MAX_OPS:
                raise SafePickleError(f"{what}: more than {MAX_OPS} opcodes")
            name = op.name
            if name in ("PROTO", "FRAME"):
                continue
            if name == "STOP":
                if len(stack) != 1:
                    raise SafePickleError(f"{what}: {len(stack)} values left at STOP")
                out = stack[0]
                if isinstance(out, (_Global, _DtypeStub, _ArrayStub)):
                    raise SafePickleError(f"{what}: the pickle ends in an unfinished numpy object")
                return out
            if name == "MARK":
                stack.append(_MARK)
            elif name == "POP":
                pop()
            elif name == "POP_MARK":
                pop_mark()
            elif name == "DUP":
                stack.append(stack[-1] if stack else pop())
            elif name == "NONE":
                stack.append(None)
            elif name in ("NEWTRUE", "NEWFALSE"):
                stack.append(name == "NEWTRUE")
            elif name in ("INT", "LONG", "BININT", "BININT1", "BININT2", "LONG1", "LONG4", "FLOAT", "BINFLOAT"):
                stack.append(arg)  # genops has decoded the number (INT "01"/"00" are bools in protocol 0)
            elif name in ("UNICODE", "BINUNICODE", "SHORT_BINUNICODE", "BINUNICODE8"):
                stack.append(arg)
            elif name in ("STRING", "BINSTRING", "SHORT_BINSTRING"):
                stack.append(arg.decode("latin-1") if isinstance(arg, bytes) else arg)
            elif name in ("BINBYTES", "SHORT_BINBYTES", "BINBYTES8"):
                stack.append(bytes(arg))
            elif name == "BYTEARRAY8":
                stack.append(bytearray(arg))
            elif name == "EMPTY_LIST":
                stack.append([])
            elif name == "LIST":
                stack.append(pop_mark())
            elif name == "APPEND":
                v = pop()
                lst = stack[-1] if stack else None
                if not isinstance(lst, list):
                    raise SafePickleError(f"{what}: APPEND to a {type(lst).__name__}")
                lst.append(v)
            elif name == "APPENDS":
                items = pop_mark()
                lst = stack[-1] if stack else None
                if not isinstance(lst, list):
                    raise SafePickleError(f"{what}: APPENDS to a {type(lst).__name__}")
                lst.extend(items)
            elif name == "EMPTY_TUPLE":
                stack.append(())
            elif name == "TUPLE":
                stack.append(tuple(pop_mark()))
            elif name in ("TUPLE1", "TUPLE2", "TUPLE3"):
                k = int(name[-1])
                items = [pop() for _ in range(k)][::-1]
                stack.append(tuple(items))
            elif name == "EMPTY_DICT":
                stack.append({})
            elif name == "DICT":
                items = pop_mark()
                if len(items) % 2:
                    raise SafePickleError(f"{what}: DICT with an odd number of items")
                stack.append({_hashable(items[i], what): items[i + 1] for i in range(0, len(items), 2)})
            elif name in ("SETITEM", "SETITEMS"):
                items = [pop(), pop()][::-1] if name == "SETITEM" else pop_mark()
                d = stack[-1] if stack else None
                if not isinstance(d, dict) or len(items) % 2:
                    raise SafePickleError(f"{what}: {name} on a {type(d).__name__}")
                for i in range(0, len(items), 2):
                    d[_hashable(items[i], what)] = items[i + 1]
            elif name in ("GLOBAL", "STACK_GLOBAL"):
                if name == "GLOBAL":
                    module, _, qual = arg.partition(" ")
                else:
                    qual, module = pop(), pop()
                    if not isinstance(module, str) or not isinstance(qual, str):
                        raise SafePickleError(f"{what}: STACK_GLOBAL needs two strings")
                kind = _ALLOWED.get((module, qual))
                if kind is None:
                    raise RefusedPickleError(f"{what}: refusing to unpickle global '{module}.{qual}' (only numpy arrays, "
                                             "scalars, dicts and lists are allowed)")  # fmt: skip
                stack.append(_Global(kind, f"{module}.{qual}"))
            elif name == "REDUCE":
                args, fn = pop(), pop()
                if not isinstance(fn, _Global):
                    raise RefusedPickleError(f"{what}: REDUCE of a {type(fn).__name__}")
                stack.append(_call(fn, args, what))
            elif name == "BUILD":
                state = pop()
                stack.append(_build(pop(), state, what))
            elif name in ("PUT", "BINPUT", "LONG_BINPUT", "MEMOIZE"):
                if not stack:
                    raise SafePickleError(f"{what}: {name} on an empty stack")
                memo[len(memo) if name == "MEMOIZE" else int(arg)] = stack[-1]
            elif name in ("GET", "BINGET", "LONG_BINGET"):
                if int(arg) not in memo:
                    raise SafePickleError(f"{what}: memo key {arg} missing")
                stack.append(memo[int(arg)])
            else:
                raise RefusedPickleError(f"{what}: refusing pickle opcode {name} (only plain data and numpy arrays are read)")
    except (RefusedPickleError, SafePickleError):
        raise
    except (ValueError, TypeError, IndexError, KeyError, OverflowError, UnicodeError, MemoryError, RecursionError) as e:
        raise SafePickleError(f"{what}: truncated or corrupt pickle ({type(e).__name__}: {e})") from e
    raise SafePickleError(f"{what}: truncated pickle (no STOP)")


def count_elements(obj: Any, cap: int, max_depth: int = 8) -> int:
    """Number of leaf values in nested lists / tuples / arrays, counting a shared sub-list every time
    it is referenced (what `np.asarray` would expand); raises SafePickleError past `cap` leaves or
    `max_depth` levels (which also catches self-referencing lists)."""
    total = 0
    stack: list[tuple[Any, int]] = [(obj, 0)]
    while stack:
        x, depth = stack.pop()
        if isinstance(x, np.ndarray):
            total += x.size
        elif isinstance(x, (list, tuple)):
            if depth >= max_depth:
                raise SafePickleError(f"nesting deeper than {max_depth} levels")
            stack.extend((v, depth + 1) for v in x)
            if len(stack) > cap:
                raise SafePickleError(f"more than {cap} values")
        else:
            total += 1
        if total > cap:
            raise SafePickleError(f"more than {cap} values")
    return total
