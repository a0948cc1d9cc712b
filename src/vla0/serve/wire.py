"""The wire format of ``vla0 serve``: msgpack messages, numpy arrays as plain maps. No pickle.

A message is a msgpack map with a ``kind`` (see ``docs/serving.md``). A numpy array travels
as the map ``{"dtype": "uint8", "shape": [224, 224, 3], "data": <raw little-endian bytes>}``;
only the dtypes in ``DTYPES`` are admitted. Everything else is msgpack's own types: maps
with string keys, lists, strings, numbers, booleans, nil. Decoding never runs code and
checks every bound before it allocates: the byte length of each array against its
declared shape, the element count against ``Limits.max_array_elements``, the nesting depth.

This module imports numpy and msgpack only: the client (``vla0.serve.client``) and the server
share it, and a robot-side install needs nothing else.
"""

from __future__ import annotations

from dataclasses import dataclass

import msgpack
import numpy as np

from vla0.errors import UserError
from vla0.keys import SCHEMA_VERSION  # noqa: F401  (the messages' version, also in a policy's metadata)

DTYPES = ("uint8", "float32", "float64", "int64")  # the only array dtypes admitted on the wire
ARRAY_KEYS = frozenset(("dtype", "shape", "data"))
MAX_DEPTH = 8  # message {obs {images {camera array}}} is 4 deep; more is not a vla0 message
MAX_NDIM = 4


class WireError(UserError):
    """A message that is not valid on the wire (the reply names the problem)."""


@dataclass(frozen=True)
class Limits:
    """Bounds a decoder enforces before it allocates anything."""

    max_array_elements: int = 4 * 1024 * 1024 * 3  # 4 Mpixel RGB
    max_str_len: int = 64 * 1024
    max_list_len: int = 4096
    max_map_len: int = 64


# ---------------------------------------------------------------- encode


def _wire_array(a: np.ndarray) -> np.ndarray:
    """The array as one of ``DTYPES`` without changing a value, or a WireError."""
    kind = a.dtype.kind
    if a.dtype.name in DTYPES:
        return a
    if kind in "iu" and (a.size == 0 or (a.min() >= np.iinfo(np.int64).min and a.max() <= np.iinfo(np.int64).max)):
        return a.astype(np.int64)  # int8..int32, uint16..uint64 that fit: exact
    if kind == "f" and a.dtype.itemsize < 4:
        return a.astype(np.float32)  # float16: exact
    raise WireError(f"arrays of dtype {a.dtype} cannot be sent; the wire carries {', '.join(DTYPES)}")


def to_wire(value, depth: int = 0):
    """Python/numpy values -> msgpack-ready values (arrays become ``{dtype, shape, data}`` maps)."""
    if depth > MAX_DEPTH:
        raise WireError(f"the message is nested more than {MAX_DEPTH} levels deep")
    if hasattr(value, "__array__") and not isinstance(value, np.ndarray | np.generic):
        value = np.asarray(value)  # a torch tensor on the CPU, a PIL image, ...
    if isinstance(value, np.ndarray):
        a = _wire_array(value)
        a = np.ascontiguousarray(a, dtype=a.dtype.newbyteorder("<"))
        return {"dtype": a.dtype.name, "shape": list(a.shape), "data": a.tobytes()}
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, dict):
        out = {}
        for k, v in value.items():
            if not isinstance(k, str):
                raise WireError(f"map keys must be strings, got {type(k).__name__} {k!r}")
            out[k] = to_wire(v, depth + 1)
        return out
    if isinstance(value, list | tuple):
        return [to_wire(v, depth + 1) for v in value]
    if value is None or isinstance(value, bool | int | float | str | bytes):
        return value
    raise WireError(f"a {type(value).__name__} cannot be sent; use numpy arrays, numbers, strings, lists and dicts")


def pack(message: dict) -> bytes:
    return msgpack.packb(to_wire(message), use_bin_type=True)


# ---------------------------------------------------------------- decode


def _array(m: dict, limits: Limits, where: str) -> np.ndarray:
    dtype, shape, data = m["dtype"], m["shape"], m["data"]
    if dtype not in DTYPES:
        raise WireError(f"{where}: dtype {dtype!r} is not allowed; the wire carries {', '.join(DTYPES)}")
    if (
        not isinstance(shape, list)
        or len(shape) > MAX_NDIM
        or not all(isinstance(n, int) and not isinstance(n, bool) and 0 <= n for n in shape)
    ):
        raise WireError(f"{where}: shape must be a list of at most {MAX_NDIM} non-negative integers, got {shape!r}")
    count = 1
    for n in shape:
        count *= n
    if count > limits.max_array_elements:
        raise WireError(
            f"{where}: an array of shape {shape} has {count} elements, over the limit of {limits.max_array_elements}"
        )
    if not isinstance(data, bytes):
        raise WireError(f"{where}: an array's data must be bytes, got {type(data).__name__}")
    want = count * np.dtype(dtype).itemsize
    if len(data) != want:
        raise WireError(f"{where}: shape {shape} of {dtype} needs {want} bytes of data, got {len(data)}")
    return np.frombuffer(data, dtype=np.dtype(dtype).newbyteorder("<")).reshape(shape).astype(dtype)  # a writable copy


def from_wire(value, limits: Limits = Limits(), where: str = "message", depth: int = 0):
    """msgpack values -> Python/numpy values; array maps become numpy arrays."""
    if depth > MAX_DEPTH:
        raise WireError(f"the message is nested more than {MAX_DEPTH} levels deep")
    if isinstance(value, dict):
        if set(value) == ARRAY_KEYS:
            return _array(value, limits, where)
        out = {}
        for k, v in value.items():
            if not isinstance(k, str):
                raise WireError(f"{where}: map keys must be strings, got {type(k).__name__}")
            out[k] = from_wire(v, limits, f"{where}.{k}" if where != "message" else k, depth + 1)
        return out
    if isinstance(value, list):
        return [from_wire(v, limits, f"{where}[{i}]", depth + 1) for i, v in enumerate(value)]
    return value


def unpack(raw, limits: Limits = Limits()) -> dict:
    """One websocket message -> a dict with a string ``kind``, or a WireError naming the problem."""
    if isinstance(raw, str):
        raise WireError("text frames are not vla0 messages: send msgpack as a binary frame")
    try:
        value = msgpack.unpackb(
            raw,
            raw=False,
            strict_map_key=True,
            use_list=True,
            max_str_len=limits.max_str_len,
            max_bin_len=limits.max_array_elements * 8,
            max_array_len=limits.max_list_len,
            max_map_len=limits.max_map_len,
            max_ext_len=0,
        )
    except (ValueError, TypeError, msgpack.UnpackException) as e:  # ExtraData, FormatError, StackError, limits
        raise WireError(f"not a msgpack message: {type(e).__name__}: {str(e)[:200]}") from None
    if not isinstance(value, dict):
        raise WireError(f"a message must be a msgpack map, got {type(value).__name__}")
    kind = value.get("kind")
    if not isinstance(kind, str):
        raise WireError("a message needs a string 'kind'")
    return from_wire(value, limits)
