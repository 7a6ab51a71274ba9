"""Typed bus messages encoded with msgpack.

Every message is a dataclass registered under a schema name and version. On the wire it is a
msgpack map ``{"_s": schema, "_v": version, <field>: <value>, ...}``; numpy arrays travel as
``{"dt": "<f4", "sh": [n, ...], "b": <raw little-endian bytes>}``.

Field types: ``float`` (finite unless ``Annotated[float, NonFinite]``), ``int``, ``bool``, ``str``,
``dict[str, Any]``, numpy arrays (``Annotated[np.ndarray, Array(...)]``), short tuples of finite
floats (``tuple[float, float]``, ``tuple[float, ...]``: a msgpack list, as a JSON client writes a
point), and, in query replies, ``bytes`` and ``list[Any]`` (a msgpack list of plain values, as
JSON has: a reply's table rows); each optionally ``| None``.

Query requests (``@message(schema, version, request=True)``, ``amrd/messages/queries.py``) use the
same encoder and decoder with two differences: the ``_s``/``_v`` header may be absent (a plain map
from ``amrctl call`` or an older client is read as this schema), and a key that is no field is an
error (a typo must not be silently ignored by the service that acts on it). Query replies
(``reply=True``) have the optional header too, and ignore keys they do not know (``ok``, and
fields a newer daemon added).

Decoding never trusts the payload: random bytes, a wrong schema or version, a missing field, a
wrong type, a wrong dtype or shape, or NaN/inf where a finite number is required all raise
``DecodeError`` (one error type, which the bus layer counts and logs).

One encoder (``to_wire`` then msgpack) and one decoder (msgpack, then ``from_wire`` field by
field). A 1600-point LaserScan costs tens of microseconds either way (``python -m bench bus``),
well under a millisecond per scan at 15-20 Hz; arrays are neither copied on encode (msgpack reads
their buffer) nor on decode (read-only views of the payload).

Why not msgspec (typed msgpack structs in C: the same bytes, 3.4 us encode / 12.8 us typed
decode of a warm LaserScan in ``python -m bench bus``), weighed again once the query requests
and replies were typed: a ``msgspec.Struct`` could declare topics and queries alike, but what a
declaration here carries beyond types would become checks after msgspec's decode -- finite
floats and arrays, dtype and shape, errors naming ``<schema>.<field>`` with a reason, a header
that a request may omit, unknown keys refused in requests and ignored in replies, version
upgrades -- so the dataclass would stay the declaration and msgspec a second layer under it,
for tens of microseconds per scan.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from collections.abc import Callable
from typing import Any, ClassVar, TypeVar, dataclass_transform, get_args, get_origin, get_type_hints

import msgpack
import numpy as np


class DecodeError(ValueError):
    """A payload that is not a valid message of the expected schema. ``reason`` is the word a
    queryable's error reply carries: ``not_a_number`` for NaN/inf where a finite number is
    required, ``bad_request`` for everything else. ``field`` names the field at fault (None when
    the whole payload is)."""

    def __init__(self, message: str, reason: str = "bad_request", field: str | None = None) -> None:
        super().__init__(message)
        self.reason = reason
        self.field = field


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
_MAX_PAYLOAD = 64 * 1024 * 1024

M = TypeVar("M", bound="Message")


@dataclasses.dataclass(frozen=True)
class _FieldSpec:
    name: str
    kind: str  # float, int, bool, str, dict, array, floats, bytes, list
    optional: bool
    array: Array | None = None
    finite: bool = True
    has_default: bool = False
    length: int | None = None  # floats: the tuple's fixed length (None: any)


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
    if origin is dict or tp is dict:
        return _FieldSpec(name, "dict", optional, has_default=has_default)
    if origin is list or tp is list:
        return _FieldSpec(name, "list", optional, has_default=has_default)
    if tp is bytes:
        return _FieldSpec(name, "bytes", optional, has_default=has_default)
    if origin is tuple:
        items = get_args(tp)
        if items and all(a is float for a in items):
            return _FieldSpec(name, "floats", optional, has_default=has_default, length=len(items))
        if len(items) == 2 and items[0] is float and items[1] is Ellipsis:
            return _FieldSpec(name, "floats", optional, has_default=has_default)
        raise TypeError(f"field {name}: only tuples of floats are supported, got {tp!r}")
    for kind, t in (("bool", bool), ("int", int), ("float", float), ("str", str)):
        if tp is t:
            return _FieldSpec(name, kind, optional, finite=finite, has_default=has_default)
    raise TypeError(f"field {name}: unsupported type {tp!r} (float, int, bool, str, dict, list, bytes, arrays, float tuples)")


class Message:
    """Base class of bus messages. Subclasses are declared with ``@message(schema, version)``."""

    _schema: ClassVar[str] = ""
    _version: ClassVar[int] = 0
    _fields: ClassVar[tuple[_FieldSpec, ...]] = ()
    _request: ClassVar[bool] = False
    _reply: ClassVar[bool] = False
    _upgrades: ClassVar[dict[int, Callable[[dict[str, Any]], dict[str, Any]]]] = {}
    _field_names: ClassVar[tuple[str, ...]] = ()

    # --- encoding ---------------------------------------------------------------------------
    def to_wire(self) -> dict[str, Any]:
        out: dict[str, Any] = {"_s": self._schema, "_v": self._version}
        for f in self._fields:
            out[f.name] = _encode_value(f, getattr(self, f.name))
        return out

    def encode(self) -> bytes:
        return msgpack.packb(self.to_wire(), use_bin_type=True)

    # --- decoding ---------------------------------------------------------------------------
    @classmethod
    def decode(cls: type[M], payload: bytes | bytearray | memoryview) -> M:
        try:
            if len(payload) > _MAX_PAYLOAD:
                raise DecodeError(f"payload of {len(payload)} bytes exceeds the limit")
            obj = msgpack.unpackb(payload, raw=False, strict_map_key=False)
        except DecodeError:
            raise
        except Exception as exc:  # msgpack raises many types on garbage
            raise _not_msgpack(exc) from None
        return cls.from_wire(obj)

    @classmethod
    def from_wire(cls: type[M], obj: Any) -> M:
        """The message a wire map holds (``Message.from_wire``: any registered schema), after
        every check, field by field in declaration order; ``DecodeError`` naming what is wrong."""
        target = _check_header(cls, obj)
        if target._upgrades and (version := obj.get("_v")) != target._version and type(version) is int:
            try:
                obj = target._upgrades[version](obj)
            except Exception as exc:
                raise DecodeError(f"{target._schema}: version {version} payload does not upgrade: {exc}") from None
        if target._request:
            unknown = sorted(str(k) for k in obj if k not in target._field_names and k not in ("_s", "_v"))
            if unknown:
                raise DecodeError(f"{target._schema}: unknown key(s) {unknown}; accepted: "
                                  f"{', '.join(target._field_names) or 'none (an empty request)'}", field=unknown[0])
        kwargs: dict[str, Any] = {}
        for f in target._fields:
            if f.name not in obj:
                if f.has_default:
                    continue
                raise DecodeError(f"{target._schema}: missing field {f.name!r}", field=f.name)
            kwargs[f.name] = _decode_value(target._schema, f, obj[f.name])
        try:
            return target(**kwargs)  # type: ignore[return-value]
        except DecodeError as exc:  # __post_init__ naming its field (FieldError)
            raise DecodeError(f"{target._schema}.{exc.field}: {exc}" if exc.field else f"{target._schema}: {exc}",
                              exc.reason, exc.field) from None
        except Exception as exc:  # __post_init__ validation
            raise DecodeError(f"{target._schema}: {exc}") from None

    def to_dict(self) -> dict[str, Any]:
        """Plain-Python view (arrays as lists) for printing as JSON."""
        out: dict[str, Any] = {"schema": self._schema}
        for f in self._fields:
            v = getattr(self, f.name)
            out[f.name] = _plain(v)
        return out


def _not_msgpack(exc: Exception) -> DecodeError:
    detail = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
    return DecodeError(f"not a msgpack payload: {detail}")


def _check_header(cls: type[Message], obj: Any) -> type[Message]:
    """The class a wire map decodes to (``cls`` itself unless ``cls`` is ``Message``), after
    checking it is a map with the right schema and version; ``DecodeError`` otherwise."""
    if not isinstance(obj, dict):
        raise DecodeError(f"expected a msgpack map, got {type(obj).__name__}")
    schema = obj.get("_s")
    if schema is None and (cls._request or cls._reply):
        return cls  # a plain map asking this queryable (amrctl call, older clients)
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
        if type(version) is int and version in target._upgrades:
            return target  # from_wire upgrades the map first
        raise DecodeError(f"{target._schema}: unsupported version {version!r} (expected {target._version})")
    return target


def _plain(v: Any) -> Any:
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    return v


def _encode_value(f: _FieldSpec, v: Any) -> Any:
    if v is None:
        return None
    if f.kind == "array":
        assert f.array is not None
        want = _wire_dtype(f.array.dtype)
        a: np.ndarray = v if (type(v) is np.ndarray and v.dtype == want and v.flags.c_contiguous) else np.ascontiguousarray(v, dtype=want)
        # memoryview: msgpack copies the buffer once into its output, no intermediate bytes
        return {"dt": want.str, "sh": list(a.shape), "b": a.data.cast("B") if a.size else b""}
    if f.kind == "float":
        return float(v)
    if f.kind == "floats":
        return [float(x) for x in v]
    if f.kind == "int":
        return int(v)
    if isinstance(v, np.generic):
        return v.item()
    return v


# Field kinds whose wire value must be of exactly this Python type (a bool is not an int here).
_EXACT_KINDS: dict[str, tuple[type, str]] = {
    "int": (int, "an integer"), "bool": (bool, "a boolean"), "str": (str, "a string"), "dict": (dict, "a map"),
    "list": (list, "a list"), "bytes": (bytes, "bytes"),
}


def _decode_value(schema: str, f: _FieldSpec, v: Any) -> Any:
    # Error texts name "<schema>.<field>"; they are built only when raised (this is per field
    # of every received message).
    if v is None:
        if f.optional:
            return None
        raise DecodeError(f"{schema}.{f.name}: null where a value is required", field=f.name)
    k = f.kind
    if k == "float":
        if type(v) not in (float, int):
            raise DecodeError(f"{schema}.{f.name}: expected a number, got {type(v).__name__}", field=f.name)
        v = float(v)
        if f.finite and not math.isfinite(v):
            raise DecodeError(f"{schema}.{f.name}: must be finite, got {v}", "not_a_number", field=f.name)
        return v
    if k == "floats":
        return _decode_floats(schema, f, v)
    exact = _EXACT_KINDS.get(k)
    if exact is not None:
        t, what = exact
        if type(v) is not t:
            raise DecodeError(f"{schema}.{f.name}: expected {what}, got {type(v).__name__}", field=f.name)
        return v
    if k == "array":
        return _decode_array(schema, f.name, f.array, v)  # type: ignore[arg-type]
    return v


def _decode_floats(schema: str, f: _FieldSpec, v: Any) -> tuple[float, ...]:
    if type(v) not in (list, tuple):
        raise DecodeError(f"{schema}.{f.name}: expected a list of numbers, got {type(v).__name__}", field=f.name)
    if f.length is not None and len(v) != f.length:
        raise DecodeError(f"{schema}.{f.name}: expected {f.length} numbers, got {len(v)}", field=f.name)
    if len(v) > 1024:
        raise DecodeError(f"{schema}.{f.name}: {len(v)} numbers is more than a short tuple holds (1024)", field=f.name)
    out = []
    for i, x in enumerate(v):
        if type(x) not in (float, int):
            raise DecodeError(f"{schema}.{f.name}.{i}: expected a number, got {type(x).__name__}", field=f.name)
        if not math.isfinite(x):
            raise DecodeError(f"{schema}.{f.name}.{i}: must be finite, got {x}", "not_a_number", field=f.name)
        out.append(float(x))
    return tuple(out)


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
        raise DecodeError(f"{schema}.{name}: expected an array map with dt, sh, b", field=name)
    dt, sh, b = v["dt"], v["sh"], v["b"]
    if type(dt) is not str or type(b) is not bytes or type(sh) is not list:
        raise DecodeError(f"{schema}.{name}: malformed array header", field=name)
    want = _wire_dtype(spec.dtype)
    if dt != want.str:
        try:
            got = _wire_dtype(dt) if len(dt) < 16 else None
        except Exception:
            got = None
        if got is None or np.dtype(dt) != want:
            raise DecodeError(f"{schema}.{name}: expected dtype {want.str}, got {dt!r}" if got is None else
                              f"{schema}.{name}: expected dtype {want.str}, got {np.dtype(dt).str}", field=name)
    n = 1
    for d in sh:
        if type(d) is not int or not 0 <= d < 2**31:
            raise DecodeError(f"{schema}.{name}: bad shape {sh!r}", field=name)
        n *= d
    if spec.ndim is not None and len(sh) != spec.ndim:
        raise DecodeError(f"{schema}.{name}: expected {spec.ndim} dimensions, got shape {tuple(sh)}", field=name)
    if spec.shape is not None:
        if len(sh) != len(spec.shape) or any(e is not None and e != d for e, d in zip(spec.shape, sh)):
            raise DecodeError(f"{schema}.{name}: expected shape {spec.shape}, got {tuple(sh)}", field=name)
    if n * want.itemsize != len(b):
        raise DecodeError(f"{schema}.{name}: {len(b)} bytes do not hold shape {tuple(sh)} of {want.str}", field=name)
    a = np.frombuffer(b, dtype=want)
    if len(sh) != 1:
        a = a.reshape(sh)
    if spec.finite and want.kind == "f" and n and not _all_finite(a):
        raise DecodeError(f"{schema}.{name}: array must be finite", field=name)
    if not want.isnative:  # big-endian hosts only
        a = a.astype(want.newbyteorder("="))
    return a


@dataclass_transform(kw_only_default=True)
def message(schema: str, version: int = 1, *, request: bool = False, reply: bool = False,
            upgrades: dict[int, Callable[[dict[str, Any]], dict[str, Any]]] | None = None) -> Callable[[type[M]], type[M]]:
    """Class decorator: make a dataclass message registered under ``schema``/``version``
    (``dataclass_transform`` tells type checkers about the generated keyword-only ``__init__``).
    ``request``: a query request (header optional, unknown keys refused); ``reply``: a query
    reply (header optional, unknown keys ignored); see the module doc. ``upgrades``: for an older
    version N of the schema, the function that turns its wire map into this version's (old
    recordings keep decoding)."""

    def wrap(cls: type[M]) -> type[M]:
        if schema in _REGISTRY and _REGISTRY[schema].__qualname__ != cls.__qualname__:
            raise TypeError(f"schema {schema!r} already registered by {_REGISTRY[schema]!r}")
        dc: Any = dataclasses.dataclass(kw_only=True)(cls)
        hints = get_type_hints(dc, include_extras=True)
        specs = []
        for fld in dataclasses.fields(dc):
            has_default = fld.default is not dataclasses.MISSING or fld.default_factory is not dataclasses.MISSING
            specs.append(_spec_for(fld.name, hints[fld.name], has_default))
        dc._schema = schema
        dc._version = version
        dc._fields = tuple(specs)
        dc._request = request
        dc._reply = reply
        dc._upgrades = dict(upgrades or {})
        dc._field_names = tuple(f.name for f in specs)
        _REGISTRY[schema] = dc
        return dc

    return wrap


def registered_schemas() -> dict[str, type[Message]]:
    return dict(_REGISTRY)


def decode_any(payload: bytes) -> Message:
    """Decode a payload of any registered schema (used by ``amrctl tap``)."""
    return Message.decode(payload)
