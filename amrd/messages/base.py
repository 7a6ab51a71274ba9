"""Typed bus messages encoded with msgpack.

Every message is a dataclass registered under a schema name and version. On the wire it is a
msgpack map ``{"_s": schema, "_v": version, <field>: <value>, ...}``; numpy arrays travel as
``{"dt": "<f4", "sh": [n, ...], "b": <raw little-endian bytes>}``.

Decoding never trusts the payload: random bytes, a wrong schema or version, a missing field, a
wrong type, a wrong dtype or shape, or NaN/inf where a finite number is required all raise
``DecodeError`` (one error type, which the bus layer counts and logs).

Speed: a LaserScan travels at 15-20 Hz and is decoded by several services, so the ``@message``
decorator compiles, once per class, an encoder and a decoder specialised to its fields (plain
Python generated from the field specs: no per-field dispatch, no per-call dtype work; ``decode``
is one frame from ``unpackb`` to the constructor, 1-D arrays checked inline, float arrays
screened for NaN/inf by their top bytes before numpy). At sensor rates every call runs with
cold caches, so what costs is the number of distinct operations, not the bytes (see
``bench/bench_bus.py``). The compiled decoder only *accepts*: it recognises the common,
valid shape of each field with the cheapest exact-type tests, and hands anything else to the
reference decoder below (``_decode_value`` / ``_decode_array``), which either accepts it too
(an int where a float is expected, an optional None, a missing field with a default) or raises
the ``DecodeError`` that says what is wrong. So every check lives in one place, and the fast
path can only be narrower than the reference, never more lenient (the tests compare the two on
fuzzed payloads).
"""

from __future__ import annotations

import dataclasses
import math
import struct
import threading
import types
import typing
from collections.abc import Callable
from typing import Any, ClassVar, TypeVar, dataclass_transform, get_args, get_origin, get_type_hints

import msgpack
import numpy as np


class DecodeError(ValueError):
    """A payload that is not a valid message of the expected schema."""


@dataclasses.dataclass(frozen=True)
class Array:
    """Annotation for ndarray fields: ``Annotated[np.ndarray, Array("float32", ndim=1)]``.

    ``ndim=None`` accepts any rank; ``shape`` entries of ``None`` are free. Float arrays must be
    finite unless ``finite=False``.
    """

    dtype: str
    ndim: int | None = None
    shape: tuple[int | None, ...] | None = None
    finite: bool = True


class NonFinite:
    """Marker: ``Annotated[float, NonFinite]`` lets a float field carry NaN/inf."""


_REGISTRY: dict[str, type[Message]] = {}
# The compiled ``from_wire(obj)`` of every declared class, by schema and by class.
_DECODER_BY_SCHEMA: dict[str, Any] = {}
_DECODER_BY_CLASS: dict[type, Any] = {}
_MAX_PAYLOAD = 64 * 1024 * 1024

M = TypeVar("M", bound="Message")


@dataclasses.dataclass(frozen=True)
class _FieldSpec:
    name: str
    kind: str  # float, int, bool, str, bytes, array, message, any, list, dict
    optional: bool
    array: Array | None = None
    msg_type: type[Message] | None = None
    finite: bool = True
    elem: _FieldSpec | None = None
    has_default: bool = False


def _spec_for(name: str, tp: Any, has_default: bool) -> _FieldSpec:
    optional = False
    origin = get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in get_args(tp) if a is not type(None)]
        if len(args) != 1:
            raise TypeError(f"field {name}: only Optional[X] unions are supported")
        optional = True
        tp = args[0]
        origin = get_origin(tp)
    finite = True
    arr = None
    if origin is typing.Annotated:
        base, *meta = get_args(tp)
        for m in meta:
            if isinstance(m, Array):
                arr = m
            elif m is NonFinite:
                finite = False
        tp = base
        origin = get_origin(tp)
    if tp is np.ndarray:
        if arr is None:
            raise TypeError(f"field {name}: ndarray fields need an Array(...) annotation")
        return _FieldSpec(name, "array", optional, array=arr, has_default=has_default)
    if isinstance(tp, type) and issubclass(tp, Message):
        return _FieldSpec(name, "message", optional, msg_type=tp, has_default=has_default)
    if origin in (list, tuple):
        args = get_args(tp)
        elem = _spec_for(name + "[]", args[0], False) if args else _FieldSpec(name, "any", False)
        return _FieldSpec(name, "list", optional, elem=elem, has_default=has_default)
    if origin is dict or tp is dict:
        return _FieldSpec(name, "dict", optional, has_default=has_default)
    for kind, t in (("bool", bool), ("int", int), ("float", float), ("str", str), ("bytes", bytes)):
        if tp is t:
            return _FieldSpec(name, kind, optional, finite=finite, has_default=has_default)
    if tp is Any:
        return _FieldSpec(name, "any", optional, has_default=has_default)
    raise TypeError(f"field {name}: unsupported type {tp!r}")


class Message:
    """Base class of bus messages. Subclasses are declared with ``@message(schema, version)``."""

    _schema: ClassVar[str] = ""
    _version: ClassVar[int] = 0
    _fields: ClassVar[tuple[_FieldSpec, ...]] = ()

    # --- encoding ---------------------------------------------------------------------------
    def to_wire(self) -> dict[str, Any]:
        # Reference encoder; ``@message`` replaces it by a compiled one with the same output.
        out: dict[str, Any] = {"_s": self._schema, "_v": self._version}
        for f in self._fields:
            out[f.name] = _encode_value(f, getattr(self, f.name))
        return out

    def encode(self) -> bytes:
        return _packer().pack(self.to_wire())

    # --- decoding ---------------------------------------------------------------------------
    @classmethod
    def decode(cls: type[M], payload: bytes | bytearray | memoryview) -> M:
        try:
            if len(payload) > _MAX_PAYLOAD:
                raise DecodeError(f"payload of {len(payload)} bytes exceeds the limit")
            obj = _unpackb(payload if payload.__class__ is bytes else bytes(payload), raw=False, strict_map_key=False)
        except DecodeError:
            raise
        except Exception as exc:  # msgpack raises many types on garbage
            raise _not_msgpack(exc) from None
        return cls.from_wire(obj)

    @classmethod
    def from_wire(cls: type[M], obj: Any) -> M:
        if cls is Message:
            # Any registered schema (``decode_any``, ``bus.subscribe(topic)``): look it up, then
            # the target's compiled decoder checks the rest.
            if obj.__class__ is dict:
                schema = obj.get("_s")
                decoder = _DECODER_BY_SCHEMA.get(schema) if schema.__class__ is str else None
                if decoder is not None:
                    return decoder(obj)  # type: ignore[no-any-return]
            return _from_wire_reference(cls, obj)
        decoder = _DECODER_BY_CLASS.get(cls)
        if decoder is None:  # a subclass of a message class that is not itself declared
            return _from_wire_reference(cls, obj)
        return decoder(obj)  # type: ignore[no-any-return]

    def to_dict(self) -> dict[str, Any]:
        """Plain-Python view (arrays as lists) for printing as JSON."""
        out: dict[str, Any] = {"schema": self._schema}
        for f in self._fields:
            v = getattr(self, f.name)
            out[f.name] = _plain(v)
        return out


_unpackb = msgpack.unpackb
_tls = threading.local()


def _not_msgpack(exc: Exception) -> DecodeError:
    detail = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
    return DecodeError(f"not a msgpack payload: {detail}")


def _packer() -> msgpack.Packer:
    """This thread's msgpack Packer (``packb`` builds a new Packer and its buffer on every call;
    a Packer is not thread-safe, hence one per thread). Same bytes as ``packb(use_bin_type=True)``;
    a failed pack leaves the Packer empty (msgpack resets its buffer on error)."""
    try:
        return _tls.packer  # type: ignore[no-any-return]
    except AttributeError:
        p = _tls.packer = msgpack.Packer(use_bin_type=True, autoreset=True)
        return p


def _from_wire_reference(cls: type[M], obj: Any) -> M:
    """The reference decoder of a wire map: every check, field by field, in declaration order.

    Compiled decoders defer to the pieces of this (``_check_header``, ``_decode_value``) for
    anything outside their fast path; tests use it whole as the oracle for the compiled ones.
    """
    target = _check_header(cls, obj)
    kwargs: dict[str, Any] = {}
    for f in target._fields:
        if f.name not in obj:
            if f.has_default:
                continue
            raise DecodeError(f"{target._schema}: missing field {f.name!r}")
        kwargs[f.name] = _decode_value(target._schema, f, obj[f.name])
    try:
        return target(**kwargs)  # type: ignore[return-value]
    except DecodeError:
        raise
    except Exception as exc:  # __post_init__ validation
        raise DecodeError(f"{target._schema}: {exc}") from None


def _check_header(cls: type[Message], obj: Any) -> type[Message]:
    """The class a wire map decodes to (``cls`` itself unless ``cls`` is ``Message``), after
    checking it is a map with the right schema and version; ``DecodeError`` otherwise."""
    if not isinstance(obj, dict):
        raise DecodeError(f"expected a msgpack map, got {type(obj).__name__}")
    schema = obj.get("_s")
    if not isinstance(schema, str):
        raise DecodeError("missing schema name '_s'")
    target: type[Message]
    if cls is Message:
        t = _REGISTRY.get(schema)
        if t is None:
            raise DecodeError(f"unknown schema {schema!r}")
        target = t
    else:
        if schema != cls._schema:
            raise DecodeError(f"wrong schema: expected {cls._schema!r}, got {schema!r}")
        target = cls
    version = obj.get("_v")
    if type(version) is not int or version != target._version:
        raise DecodeError(f"{target._schema}: unsupported version {version!r} (expected {target._version})")
    return target


def _plain(v: Any) -> Any:
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, Message):
        return v.to_dict()
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    return v


def _encode_value(f: _FieldSpec, v: Any) -> Any:
    if v is None:
        return None
    if f.kind == "array":
        want = _wire_dtype(f.array.dtype)  # type: ignore[union-attr]
        a = v if (type(v) is np.ndarray and v.dtype == want and v.flags.c_contiguous) else np.ascontiguousarray(v, dtype=want)
        # memoryview: msgpack copies the buffer once into its output, no intermediate bytes
        return {"dt": want.str, "sh": list(a.shape), "b": memoryview(a).cast("B") if a.size else b""}
    if f.kind == "message":
        return v.to_wire()
    if f.kind == "list" and f.elem is not None:
        return [_encode_value(f.elem, x) for x in v]
    if f.kind == "float":
        return float(v)
    if f.kind == "int":
        return int(v)
    if isinstance(v, np.generic):
        return v.item()
    return v


def _decode_value(schema: str, f: _FieldSpec, v: Any) -> Any:
    # Error texts name "<schema>.<field>"; they are built only when raised (this is per field
    # of every received message).
    if v is None:
        if f.optional:
            return None
        raise DecodeError(f"{schema}.{f.name}: null where a value is required")
    k = f.kind
    if k == "float":
        if type(v) not in (float, int):
            raise DecodeError(f"{schema}.{f.name}: expected a number, got {type(v).__name__}")
        v = float(v)
        if f.finite and not math.isfinite(v):
            raise DecodeError(f"{schema}.{f.name}: must be finite, got {v}")
        return v
    if k == "int":
        if type(v) is not int:
            raise DecodeError(f"{schema}.{f.name}: expected an integer, got {type(v).__name__}")
        return v
    if k == "bool":
        if type(v) is not bool:
            raise DecodeError(f"{schema}.{f.name}: expected a boolean, got {type(v).__name__}")
        return v
    if k == "str":
        if type(v) is not str:
            raise DecodeError(f"{schema}.{f.name}: expected a string, got {type(v).__name__}")
        return v
    if k == "bytes":
        if type(v) is not bytes:
            raise DecodeError(f"{schema}.{f.name}: expected bytes, got {type(v).__name__}")
        return v
    if k == "dict":
        if type(v) is not dict:
            raise DecodeError(f"{schema}.{f.name}: expected a map, got {type(v).__name__}")
        return v
    if k == "list":
        if type(v) is not list:
            raise DecodeError(f"{schema}.{f.name}: expected a list, got {type(v).__name__}")
        assert f.elem is not None
        return [_decode_value(schema, f.elem, x) for x in v]
    if k == "message":
        assert f.msg_type is not None
        return f.msg_type.from_wire(v)
    if k == "array":
        return _decode_array(schema, f.name, f.array, v)  # type: ignore[arg-type]
    return v


_DTYPES: dict[str, np.dtype] = {}


def _wire_dtype(name: str) -> np.dtype:
    """Little-endian numpy dtype for a dtype string, cached (dtype construction is slow)."""
    d = _DTYPES.get(name)
    if d is None:
        d = np.dtype(name).newbyteorder("<")
        _DTYPES[name] = d
    return d


_ARRAY_KEYS = frozenset(("dt", "sh", "b"))


def _all_finite(a: np.ndarray) -> bool:
    # isfinite raises no floating-point flags (a sum or dot would warn on inf - inf or overflow).
    return bool(np.isfinite(a).all())


def _decode_array(schema: str, name: str, spec: Array, v: Any) -> np.ndarray:
    # This runs for every array of every message received (four per LaserScan): it is written
    # for speed (cached dtypes, no numpy reductions on shapes), without relaxing any check.
    if type(v) is not dict or len(v) != 3 or v.keys() != _ARRAY_KEYS:
        raise DecodeError(f"{schema}.{name}: expected an array map with dt, sh, b")
    dt, sh, b = v["dt"], v["sh"], v["b"]
    if type(dt) is not str or type(b) is not bytes or type(sh) is not list:
        raise DecodeError(f"{schema}.{name}: malformed array header")
    want = _wire_dtype(spec.dtype)
    if dt != want.str:
        try:
            got = _wire_dtype(dt) if len(dt) < 16 else None
        except Exception:
            got = None
        if got is None or np.dtype(dt) != want:
            raise DecodeError(f"{schema}.{name}: expected dtype {want.str}, got {dt!r}" if got is None else
                              f"{schema}.{name}: expected dtype {want.str}, got {np.dtype(dt).str}")
    n = 1
    for d in sh:
        if type(d) is not int or not 0 <= d < 2**31:
            raise DecodeError(f"{schema}.{name}: bad shape {sh!r}")
        n *= d
    if spec.ndim is not None and len(sh) != spec.ndim:
        raise DecodeError(f"{schema}.{name}: expected {spec.ndim} dimensions, got shape {tuple(sh)}")
    if spec.shape is not None:
        if len(sh) != len(spec.shape) or any(e is not None and e != d for e, d in zip(spec.shape, sh)):
            raise DecodeError(f"{schema}.{name}: expected shape {spec.shape}, got {tuple(sh)}")
    if n * want.itemsize != len(b):
        raise DecodeError(f"{schema}.{name}: {len(b)} bytes do not hold shape {tuple(sh)} of {want.str}")
    a = np.frombuffer(b, dtype=want)
    if len(sh) != 1:
        a = a.reshape(sh)
    if spec.finite and want.kind == "f" and n and not _all_finite(a):
        raise DecodeError(f"{schema}.{name}: array must be finite")
    if not want.isnative:  # big-endian hosts only
        a = a.astype(want.newbyteorder("="))
    return a


# --- compiled codecs ----------------------------------------------------------------------------
# Generated once per message class by ``@message``. Decoder rule: accept only what the reference
# accepts, with the same value; anything else goes to ``_field_fallback`` (the reference for one
# field). Generated rather than closures per field so that a LaserScan decode is one Python frame
# with a handful of exact-type tests, not a dispatch per field.

_MISSING: Any = type("_Missing", (), {"__repr__": lambda self: "<missing>"})()
_isfinite = np.isfinite
# count_nonzero(isfinite(a)) == n: the cheapest exact "all finite" (bool .all() costs twice as
# much in numpy's reduction machinery; a sum or dot would raise floating-point warnings).
_count_nonzero = np.count_nonzero
_frombuffer = np.frombuffer
_ndarray = np.ndarray
_DIM_LIMIT = 2**31
# Float arrays up to this many bytes are screened for NaN/inf by their top bytes (see
# _inline_1d_array); larger ones by numpy alone.
_TOP_BYTE_LIMIT = 64 * 1024
# to_wire() puts arrays up to this size into its map as bytes (one memcpy, and msgpack packs
# bytes faster than a memoryview); larger ones (maps) as a memoryview, so packing that map copies
# them once, not twice. Same bytes on the wire either way. (encode() does not build the map.)
_COPY_LIMIT = 256 * 1024

# Accepting tests per scalar kind on a local ``v`` (the fast path); the reference handles the rest.
_SCALAR_ACCEPT = {
    "float": "v.__class__ is float and _isfinite_f(v)",
    "float_nonfinite": "v.__class__ is float",
    "int": "v.__class__ is int",
    "bool": "v.__class__ is bool",
    "str": "v.__class__ is str",
    "bytes": "v.__class__ is bytes",
    "dict": "v.__class__ is dict",
    "any": "v is not _MISSING and v is not None",
}
# Encoder values that go on the wire unchanged (the reference would return them as they are).
_SCALAR_PASS = {"float": "float", "int": "int", "bool": "bool", "str": "str", "bytes": "bytes", "dict": "dict"}


def _field_fallback(schema: str, f: _FieldSpec, default: Any, factory: Any) -> Any:
    """The reference decoder of one field, with the dataclass default for a missing one."""

    def fallback(v: Any) -> Any:
        if v is _MISSING:
            if factory is not dataclasses.MISSING:
                return factory()
            if default is not dataclasses.MISSING:
                return default
            raise DecodeError(f"{schema}: missing field {f.name!r}")
        return _decode_value(schema, f, v)

    return fallback


def _array_decoder(schema: str, f: _FieldSpec, fallback: Any) -> Any:
    """Fast decoder of one array field: the header, shape and byte count checked with exact-type
    tests and precomputed constants, a read-only ``frombuffer`` view (no copy), one ``isfinite``
    for float arrays. Anything unusual (another dtype spelling, a bad shape, NaN, a missing
    field) goes to ``fallback``, which accepts it as the reference does or raises."""
    spec = f.array
    assert spec is not None
    want = _wire_dtype(spec.dtype)
    if not want.isnative:  # big-endian host: the reference decoder converts the byte order
        return fallback
    want_str, itemsize = want.str, want.itemsize
    finite = spec.finite and want.kind == "f"
    if spec.shape is not None and spec.ndim is not None and spec.ndim != len(spec.shape):
        return fallback  # a contradictory annotation: nothing decodes, the reference says why
    fixed = spec.shape if spec.shape is not None else None
    ndim = len(fixed) if fixed is not None else spec.ndim

    if ndim == 1:
        want_n = fixed[0] if fixed is not None else None

        def decode_1d(v: Any) -> Any:
            if v.__class__ is dict and len(v) == 3:
                sh, b = v.get("sh"), v.get("b")
                if v.get("dt") == want_str and b.__class__ is bytes and sh.__class__ is list and len(sh) == 1:
                    n = sh[0]
                    if (n.__class__ is int and 0 <= n < _DIM_LIMIT and n * itemsize == len(b)
                            and (want_n is None or n == want_n)):
                        a = _frombuffer(b, want)
                        if not finite or _count_nonzero(_isfinite(a)) == n:
                            return a
            return fallback(v)

        return decode_1d

    def decode_nd(v: Any) -> Any:
        if v.__class__ is dict and len(v) == 3:
            sh, b = v.get("sh"), v.get("b")
            if (v.get("dt") == want_str and b.__class__ is bytes and sh.__class__ is list
                    and (ndim is None or len(sh) == ndim)):
                nbytes = itemsize
                for i, d in enumerate(sh):
                    if d.__class__ is not int or not 0 <= d < _DIM_LIMIT or (fixed is not None and fixed[i] is not None and d != fixed[i]):
                        break
                    nbytes *= d
                else:
                    if nbytes == len(b):
                        a = _frombuffer(b, want)
                        if not finite or _count_nonzero(_isfinite(a)) == a.size:
                            return a if len(sh) == 1 else a.reshape(sh)
        return fallback(v)

    return decode_nd


def _inline_1d_array(f: _FieldSpec, i: int, key: str, ns: dict[str, Any]) -> list[str]:
    """Source lines decoding array field ``i`` into ``v<i>``: the common 1-D case inline (the
    checks of ``_array_decoder``'s fast path, without its call), anything else through
    ``_dec<i>`` (that fast path, then the reference)."""
    spec = f.array
    assert spec is not None
    want = _wire_dtype(spec.dtype)
    fixed = spec.shape
    one_d = (spec.ndim == 1 and fixed is None) or (fixed is not None and len(fixed) == 1 and spec.ndim in (None, 1))
    if not (one_d and want.isnative):
        return [f"    v{i} = _dec{i}(get({key}, _MISSING))"]
    ns[f"_dt{i}"] = want
    want_n = "" if fixed is None or fixed[0] is None else f" and n == {int(fixed[0])}"
    lines = [f"    v = get({key}, _MISSING)",
             f"    if (v.__class__ is dict and len(v) == 3 and v.get('dt') == {want.str!r} and (b := v.get('b')).__class__ is bytes",
             "            and (sh := v.get('sh')).__class__ is list and len(sh) == 1 and (n := sh[0]).__class__ is int",
             f"            and 0 <= n < _DIM_LIMIT and n * {want.itemsize} == len(b){want_n}):",
             f"        v{i} = _frombuffer(b, _dt{i})"]
    if spec.finite and want.kind == "f":
        if want.itemsize in (4, 8):
            # Every NaN/inf has its exponent all ones, so its top wire byte (little-endian: the
            # last of each item) is 0x7f or 0xff. When no item's top byte is, all are finite
            # (two memchr over a strided copy: about a third of isfinite + count_nonzero's cost
            # with cold caches); otherwise -- NaN, inf or |x| >= 2**127 resp. 2**1008 -- numpy
            # decides. Large arrays go straight to numpy, which is faster warm.
            step = want.itemsize
            lines += [f"        if len(b) > _TOP_BYTE_LIMIT or b'\\x7f' in (top := b[{step - 1}::{step}]) or b'\\xff' in top:",
                      f"            if _count_nonzero(_isfinite(v{i})) != n:",
                      f"                v{i} = _fallback{i}(v)  # raises: not finite"]
        else:
            lines += [f"        if _count_nonzero(_isfinite(v{i})) != n:",
                      f"            v{i} = _fallback{i}(v)  # raises: not finite"]
    lines += ["    else:",
              f"        v{i} = _dec{i}(v)"]
    return lines


def _array_converter(f: _FieldSpec) -> Any:
    """``v -> C-contiguous little-endian ndarray of the field's dtype`` (``v`` itself when it
    already is one), or None for None: the reference encoder's conversion, constants precomputed."""
    assert f.array is not None
    want = _wire_dtype(f.array.dtype)
    canonical = np.dtype(f.array.dtype)
    # ``is`` on the dtype object is the cheap test; only valid when the host order is the wire's.
    same = canonical if canonical == want else want

    def as_wire_array(v: Any) -> Any:
        if v.__class__ is _ndarray and (v.dtype is same or v.dtype == want) and v.flags.c_contiguous:
            return v
        if v is None:
            return None
        return np.ascontiguousarray(v, dtype=want)

    return as_wire_array


def _array_encoder(f: _FieldSpec) -> Any:
    """Encoder of one array field for ``to_wire``: the reference's map, constants precomputed."""
    assert f.array is not None
    want_str = _wire_dtype(f.array.dtype).str
    as_wire_array = _array_converter(f)

    def encode_array(v: Any) -> Any:
        a = as_wire_array(v)
        if a is None:
            return None
        return {"dt": want_str, "sh": list(a.shape),
                "b": a.tobytes() if a.nbytes <= _COPY_LIMIT else memoryview(a).cast("B")}

    return encode_array


_pack_f64 = struct.Struct(">Bd").pack  # msgpack float 64: 0xcb, big-endian double
_pack_b8, _pack_b16, _pack_b32 = struct.Struct(">BB").pack, struct.Struct(">BH").pack, struct.Struct(">BI").pack


def _bin_header(n: int) -> bytes:
    """msgpack bin 8/16/32 header of an n-byte payload (what the Packer writes for bytes)."""
    if n < 0x100:
        return _pack_b8(0xC4, n)
    if n < 0x10000:
        return _pack_b16(0xC5, n)
    return _pack_b32(0xC6, n)


def _array_packer(f: _FieldSpec, key_bytes: bytes) -> Any:
    """Packs one array field (its key included) straight to msgpack: ``(head, data)`` with the
    bytes the Packer writes for the reference's ``{"dt", "sh", "b"}`` map. ``data`` is the
    contiguous array itself: the encoder's join reads it through the buffer protocol, the one
    copy of the array data on the way to the wire."""
    assert f.array is not None
    as_wire_array = _array_converter(f)
    dt_str = _wire_dtype(f.array.dtype).str
    head = key_bytes + b"\x83" + msgpack.packb("dt") + msgpack.packb(dt_str) + msgpack.packb("sh")
    bin_key = msgpack.packb("b")
    null = key_bytes + b"\xc0"

    def pack_array(v: Any, pack: Any) -> tuple[bytes, Any]:
        a = as_wire_array(v)
        if a is None:
            return null, b""
        return head + pack(list(a.shape)) + bin_key + _bin_header(a.nbytes), a

    return pack_array


def _map_header(n: int) -> bytes:
    return bytes([0x80 | n]) if n < 16 else b"\xde" + n.to_bytes(2, "big")


def _compile_codec(cls: type[Message]) -> tuple[Any, Any, Any, Any, str]:
    """Generate ``to_wire(self)``, ``encode(self)``, ``from_wire(obj)`` and ``decode(cls, payload)``
    for a declared message class."""
    schema, version = cls._schema, cls._version
    dc_fields = {fld.name: fld for fld in dataclasses.fields(cls)}
    ns: dict[str, Any] = {"CLS": cls, "SCHEMA": schema, "VERSION": version, "DecodeError": DecodeError,
                          "_MISSING": _MISSING, "_isfinite_f": math.isfinite, "_check_header": _check_header,
                          "_encode_value": _encode_value, "_frombuffer": _frombuffer, "_isfinite": _isfinite,
                          "_count_nonzero": _count_nonzero, "_DIM_LIMIT": _DIM_LIMIT, "_TOP_BYTE_LIMIT": _TOP_BYTE_LIMIT}
    # The body of from_wire(obj); decode(cls, payload) is the same body after its unpackb, so a
    # received message costs one Python frame for the whole decode (at 15-20 Hz every frame and
    # every distinct call runs with cold caches, ~10x its warm cost: see bench_bus).
    dec = ["    if (obj.__class__ is not dict or (v := obj.get('_s')).__class__ is not str or v != SCHEMA",
           "            or (v := obj.get('_v')).__class__ is not int or v != VERSION):",
           "        _check_header(CLS, obj)  # raises unless obj is a well-formed map of a dict subclass",
           "    get = obj.get"]
    enc = ["def to_wire(self):"]
    wire_items = ["'_s': SCHEMA", "'_v': VERSION"]
    call_args = []
    for i, f in enumerate(cls._fields):
        fld = dc_fields[f.name]
        key = repr(f.name)
        fb = f"_fallback{i}"
        ns[fb] = _field_fallback(schema, f, fld.default, fld.default_factory)
        # decoder
        if f.kind == "array":
            ns[f"_dec{i}"] = _array_decoder(schema, f, ns[fb])
            dec += _inline_1d_array(f, i, key, ns)
        elif f.kind == "message":
            ns[f"_type{i}"] = f.msg_type
            dec += [f"    v{i} = get({key}, _MISSING)",
                    f"    v{i} = {fb}(v{i}) if v{i} is _MISSING or v{i} is None else _type{i}.from_wire(v{i})"]
        elif f.kind == "list":  # elements are checked one by one by the reference
            dec.append(f"    v{i} = {fb}(get({key}, _MISSING))")
        else:
            accept = _SCALAR_ACCEPT["float_nonfinite" if f.kind == "float" and not f.finite else f.kind]
            dec += [f"    v = get({key}, _MISSING)",
                    f"    v{i} = v if {accept} else {fb}(v)"]
        call_args.append(f"{f.name}=v{i}")
        # encoder
        enc.append(f"    v{i} = self.{f.name}")
        if f.kind == "array":
            ns[f"_enc{i}"] = _array_encoder(f)
            wire_items.append(f"{key}: _enc{i}(v{i})")
        else:
            ns[f"_spec{i}"] = f
            if f.kind == "message":
                value = f"None if v{i} is None else v{i}.to_wire()"
            elif f.kind in _SCALAR_PASS:
                value = f"v{i} if v{i}.__class__ is {_SCALAR_PASS[f.kind]} else _encode_value(_spec{i}, v{i})"
            else:
                value = f"_encode_value(_spec{i}, v{i})"
            wire_items.append(f"{key}: {value}")
    dec += ["    try:",
            f"        return CLS({', '.join(call_args)})",
            "    except DecodeError:",
            "        raise",
            "    except Exception as exc:  # __post_init__ validation",
            "        raise DecodeError(f'{SCHEMA}: {exc}') from None"]
    # decode(cls, payload): an undeclared subclass, a non-bytes or oversized payload take the
    # generic Message.decode (which converts, refuses or defers to the reference decoder).
    ns["_generic_decode"] = Message.decode.__func__  # type: ignore[attr-defined]
    ns["_unpackb"] = _unpackb
    ns["_not_msgpack"] = _not_msgpack
    ns["_MAX_PAYLOAD"] = _MAX_PAYLOAD
    decode_src = ["def decode(cls, payload):",
                  "    if cls is not CLS or payload.__class__ is not bytes or len(payload) > _MAX_PAYLOAD:",
                  "        return _generic_decode(cls, payload)",
                  "    try:",
                  "        obj = _unpackb(payload, raw=False, strict_map_key=False)",
                  "    except Exception as exc:  # msgpack raises many types on garbage",
                  "        raise _not_msgpack(exc) from None"] + dec
    dec = ["def from_wire(obj):"] + dec
    enc.append("    return {" + ", ".join(wire_items) + "}")
    # encode(): the msgpack bytes of to_wire(), written piece by piece (a map's encoding is its
    # header followed by the encodings of its keys and values), so no wire dict is built and the
    # array data is copied once, by the final join. Anything but a plain float, an array or None
    # is packed by the Packer from the reference encoder's value.
    ns["_packer"] = _packer
    ns["_pack_f64"] = _pack_f64
    ns["_join"] = b"".join
    pk = ["def encode_general(self):", "    pack = _packer().pack"]
    # encode(): the same bytes, with 1-D arrays of the field's (native) dtype packed inline --
    # no converter call, no flags or shape objects; contiguity is left to the join, whose buffer
    # request refuses a strided array (TypeError), and then encode_general converts it.
    fast = ["def encode(self):", "    pack = _packer().pack"]
    fast_pieces: list[str] = []
    inlined = False
    ns.update(_ndarray=_ndarray, _b8=_pack_b8, _b16=_pack_b16, _b32=_pack_b32)
    pieces = []
    prefix = _map_header(len(cls._fields) + 2) + msgpack.packb("_s") + msgpack.packb(schema) + msgpack.packb("_v") + msgpack.packb(version)
    for i, f in enumerate(cls._fields):
        key_bytes = msgpack.packb(f.name)
        pk.append(f"    v{i} = self.{f.name}")
        fast.append(f"    v{i} = self.{f.name}")
        if f.kind == "array":
            ns[f"_pka{i}"] = _array_packer(f, prefix + key_bytes)
            pk.append(f"    h{i}, d{i} = _pka{i}(v{i}, pack)")
            pieces += [f"h{i}", f"d{i}"]
            spec = f.array
            assert spec is not None
            want = _wire_dtype(spec.dtype)
            if want.isnative and (spec.ndim == 1 or (spec.shape is not None and len(spec.shape) == 1)):
                inlined = True
                ns[f"_cdt{i}"] = np.dtype(spec.dtype)
                ns[f"_ahead{i}"] = (prefix + key_bytes + b"\x83" + msgpack.packb("dt") + msgpack.packb(want.str)
                                    + msgpack.packb("sh") + b"\x91")
                ns["_bkey"] = msgpack.packb("b")
                fast += [f"    if v{i}.__class__ is _ndarray and ((dt := v{i}.dtype) is _cdt{i} or dt == _cdt{i}) and v{i}.ndim == 1:",
                         f"        n = len(v{i})",
                         f"        nb = n * {want.itemsize}",
                         f"        h{i} = _ahead{i} + pack(n) + _bkey + (_b8(0xC4, nb) if nb < 0x100 else _b16(0xC5, nb) if nb < 0x10000 else _b32(0xC6, nb))",
                         "    else:",
                         f"        h{i}, v{i} = _pka{i}(v{i}, pack)"]
                fast_pieces += [f"h{i}", f"v{i}"]
            else:
                fast.append(f"    h{i}, d{i} = _pka{i}(v{i}, pack)")
                fast_pieces += [f"h{i}", f"d{i}"]
            prefix = b""
            continue
        ns[f"_key{i}"] = prefix + key_bytes
        prefix = b""
        pieces.append(f"_key{i}")
        if f.kind == "float":
            pieces.append(f"_pack_f64(0xCB, v{i}) if v{i}.__class__ is float else pack(_encode_value(_spec{i}, v{i}))")
        elif f.kind == "message":
            pieces.append(f"pack(None if v{i} is None else v{i}.to_wire())")
        elif f.kind in _SCALAR_PASS:
            pieces.append(f"pack(v{i} if v{i}.__class__ is {_SCALAR_PASS[f.kind]} else _encode_value(_spec{i}, v{i}))")
        else:
            pieces.append(f"pack(_encode_value(_spec{i}, v{i}))")
        fast_pieces += pieces[-2:]
    if prefix:  # a message without fields
        ns["_key_end"] = prefix
        pieces.append("_key_end")
        fast_pieces.append("_key_end")
    pk.append("    return _join((" + ", ".join(pieces) + ",))")
    if inlined:
        fast += ["    try:",
                 "        return _join((" + ", ".join(fast_pieces) + ",))",
                 "    except TypeError:  # a strided array: encode_general makes it contiguous",
                 "        return encode_general(self)"]
    else:
        fast = ["encode = encode_general"]
    pk += [""] * 3 + fast
    source = "\n\n\n".join("\n".join(part) for part in (enc, pk, dec, decode_src)) + "\n"
    exec(compile(source, f"<amrd.messages codec {schema}>", "exec"), ns)  # noqa: S102 - our own generated source
    return ns["to_wire"], ns["encode"], ns["from_wire"], ns["decode"], source



@dataclass_transform(kw_only_default=True)
def message(schema: str, version: int = 1) -> Callable[[type[M]], type[M]]:
    """Class decorator: make a dataclass message registered under ``schema``/``version``
    (``dataclass_transform`` tells type checkers about the generated keyword-only ``__init__``)."""

    def wrap(cls: type[M]) -> type[M]:
        if schema in _REGISTRY and _REGISTRY[schema].__qualname__ != cls.__qualname__:
            raise TypeError(f"schema {schema!r} already registered by {_REGISTRY[schema]!r}")
        dc = dataclasses.dataclass(kw_only=True)(cls)
        hints = get_type_hints(dc, include_extras=True)
        specs = []
        for fld in dataclasses.fields(dc):
            has_default = fld.default is not dataclasses.MISSING or fld.default_factory is not dataclasses.MISSING
            specs.append(_spec_for(fld.name, hints[fld.name], has_default))
        dc._schema = schema  # type: ignore[attr-defined]
        dc._version = version  # type: ignore[attr-defined]
        dc._fields = tuple(specs)  # type: ignore[attr-defined]
        to_wire, encode, from_wire, decode, source = _compile_codec(dc)
        dc.to_wire = to_wire  # type: ignore[method-assign]
        dc.encode = encode  # type: ignore[method-assign]
        dc.decode = classmethod(decode)  # type: ignore[method-assign, assignment]
        dc._codec_source = source  # type: ignore[attr-defined]
        _REGISTRY[schema] = dc
        _DECODER_BY_SCHEMA[schema] = from_wire
        _DECODER_BY_CLASS[dc] = from_wire
        return dc

    return wrap


def registered_schemas() -> dict[str, type[Message]]:
    return dict(_REGISTRY)


def decode_any(payload: bytes) -> Message:
    """Decode a payload of any registered schema (used by ``amrctl tap``)."""
    return Message.decode(payload)
