"""Config base: every section is a strict pydantic model (unknown keys, wrong types and
out-of-range values are refused) and every field carries its default and unit.

Naming rule: a field's name ends with its unit (``_m``, ``_s``, ``_hz``, ``_rad``, ``_mps``,
``_radps``, ``_pct``) unless it is dimensionless.

Rules for the whole config, here once: no number anywhere may be infinite or NaN
(``allow_inf_nan=False``: ``stale_pose_s: .inf`` would switch a safety stop off, and ``gt=0``
lets infinity through), and an unknown key gets the closest known keys of its section as
"did you mean" suggestions. Safety-relevant values also carry an upper bound in their own
section (timeouts, speed limits, covariance limits), so that a typo cannot disable them.
"""

from __future__ import annotations

import difflib
import typing
from collections.abc import Mapping
from typing import Any, Self

from pydantic import BaseModel, ConfigDict, Field, ValidationError  # noqa: F401  (re-exported)


class Section(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, validate_default=True, validate_assignment=True,
                              allow_inf_nan=False)

    def replaced(self, **changes: Any) -> Self:
        """A validated copy with ``changes`` applied: how a test, a bench or a tool varies a value,
        naming each value it changes (``model_copy(update=...)`` would skip every check of the
        section, so the section's fields and validators are the one check of a value). A tuple
        given for a list field is taken as the list. ``ConfigError`` names each bad value."""
        data = self.model_dump()
        for key, value in changes.items():
            data[key] = list(value) if isinstance(value, tuple) and isinstance(data.get(key), list) else value
        try:
            return self.model_validate(data)
        except ValidationError as exc:
            raise ConfigError(f"{type(self).__name__} with {', '.join(changes)} changed",
                              format_validation_error(exc, type(self))) from None

    def model_copy(self, *, update: Mapping[str, Any] | None = None, deep: bool = False) -> Self:
        """pydantic's copy; with ``update`` it is ``replaced(**update)``, validated, because a
        section's values are never left unchecked (pydantic's own ``update`` skips validation)."""
        if update:
            return self.replaced(**update)
        return super().model_copy(deep=deep)


class ConfigError(ValueError):
    """Invalid configuration; ``errors`` holds one line per problem, each naming the key path."""

    def __init__(self, source: str, errors: list[str]) -> None:
        self.source = source
        self.errors = errors
        super().__init__(f"{source}: invalid configuration:\n  " + "\n  ".join(errors))


_TEMPLATES = {
    "greater_than": "must be > {gt}",
    "greater_than_equal": "must be >= {ge}",
    "less_than": "must be < {lt}",
    "less_than_equal": "must be <= {le}",
    "extra_forbidden": "unknown key",
    "missing": "required key is missing",
    "float_type": "must be a number",
    "int_type": "must be an integer",
    "bool_type": "must be true or false",
    "string_type": "must be a string",
    "list_type": "must be a list",
    "dict_type": "must be a mapping",
    "model_type": "must be a mapping",
    "literal_error": "must be one of {expected}",
    "finite_number": "must be a finite number",
    "too_short": "must have at least {min_length} items",
    "too_long": "must have at most {max_length} items",
    "string_pattern_mismatch": "must match {pattern}",
    "int_from_float": "must be an integer",
    "bool_parsing": "must be true or false",
}


def _fmt_num(v: Any) -> str:
    if isinstance(v, float) and v.is_integer():
        return str(int(v))
    return str(v)


def _models_in(annotation: Any) -> list[type[BaseModel]]:
    """The pydantic models an annotation can hold (``X``, ``X | None``, ``dict[str, X]``, ``list[X]``)."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return [annotation]
    out: list[type[BaseModel]] = []
    for arg in typing.get_args(annotation):
        out += _models_in(arg)
    return out


def _known_keys(root: type[BaseModel] | None, loc: tuple[Any, ...]) -> list[str]:
    """The field names of the section that holds the key at ``loc`` (an unknown key's siblings)."""
    if root is None:
        return []
    current: list[Any] = [root]
    for part in loc[:-1]:
        nxt: list[Any] = []
        for node in current:
            if isinstance(node, type) and issubclass(node, BaseModel):
                field = node.model_fields.get(part) if isinstance(part, str) else None
                if field is not None:
                    nxt.append(field.annotation)
                    continue
            # a dict value or a list item: the models the container holds
            nxt += [m for m in _models_in(node)] if not (isinstance(node, type) and issubclass(node, BaseModel)) else []
        current = nxt
        if not current:
            return []
    keys: list[str] = []
    for node in current:
        for model in ([node] if isinstance(node, type) and issubclass(node, BaseModel) else _models_in(node)):
            keys += list(model.model_fields)
    return keys


def format_validation_error(exc: ValidationError, root: type[BaseModel] | None = None) -> list[str]:
    """One line per error: ``tracker.threshold_m: must be > 0, got -1``; with ``root`` (the
    validated model) an unknown key also names the closest known ones."""
    lines = []
    for err in exc.errors():
        path = ""
        for part in err["loc"]:
            path += f"[{part}]" if isinstance(part, int) else (f".{part}" if path else str(part))
        path = path or "<root>"
        tmpl = _TEMPLATES.get(err["type"])
        ctx = {k: _fmt_num(v) for k, v in (err.get("ctx") or {}).items()}
        if err["type"] == "value_error" and "error" in ctx:
            # our own validators: the exception text is the message (already says what is expected)
            lines.append(f"{path}: {ctx['error']}")
            continue
        if tmpl is not None:
            try:
                msg = tmpl.format(**ctx)
            except KeyError:
                msg = err["msg"]
        else:
            msg = err["msg"][0].lower() + err["msg"][1:] if err["msg"] else err["type"]
        if err["type"] == "extra_forbidden":
            key = err["loc"][-1] if err["loc"] else ""
            close = difflib.get_close_matches(str(key), _known_keys(root, tuple(err["loc"])), n=3, cutoff=0.6)
            lines.append(f"{path}: {msg}" + (f"; did you mean {' or '.join(repr(c) for c in close)}?" if close else ""))
        elif err["type"] == "missing":
            lines.append(f"{path}: {msg}")
        else:
            inp = err.get("input")
            got = _fmt_num(inp) if isinstance(inp, (int, float)) and not isinstance(inp, bool) else repr(inp)
            lines.append(f"{path}: {msg}, got {got}")
    return lines
