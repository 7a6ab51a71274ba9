"""Config base: every section is a strict pydantic model (unknown keys, wrong types and
out-of-range values are refused) and every field carries its default and unit.

Naming rule: a field's name ends with its unit (``_m``, ``_s``, ``_hz``, ``_rad``, ``_mps``,
``_radps``, ``_pct``) unless it is dimensionless.
"""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError  # noqa: F401  (re-exported)


class Section(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, validate_default=True, validate_assignment=True)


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


def format_validation_error(exc: ValidationError) -> list[str]:
    """One line per error: ``tracker.threshold_m: must be > 0, got -1``."""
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
        if err["type"] in ("missing", "extra_forbidden"):
            lines.append(f"{path}: {msg}")
        else:
            inp = err.get("input")
            got = _fmt_num(inp) if isinstance(inp, (int, float)) and not isinstance(inp, bool) else repr(inp)
            lines.append(f"{path}: {msg}, got {got}")
    return lines
