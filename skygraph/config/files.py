"""Configuration files read into pydantic models, with errors in skygraph's own words.

Every field of a configuration file is defined once, on a pydantic model derived
from `FileModel`: its name, type, default, unit (in its docstring, which becomes
its JSON Schema description) and checks (pydantic constraints such as `gt` and
`le`, and the model's own rules). Loading, writing, unknown-field warnings and the
JSON Schema all come from that one definition. This module holds what the models
share:

- `FileModel`: the base class (strict types, frozen, a null value is an absent field);
- the field types `Number`, `Integer`, `Text` and `vector(n)`; `rule_error` for a
  model's own rules, `check_dictionary` and `check_marker_id` for the marker ones;
- `load_yaml_mapping` (YAML text to a mapping, a malformed file named with line and
  column) and `require_file`;
- `validate_file(model, data, path)`: the model from a mapping, or a `ConfigError`
  `FILE: field.path: what is wrong` naming the first mistake in file order, in our
  wording (a user never sees pydantic's);
- `warn_unknown_fields`: `skygraph: warning: FILE: where: ignoring unknown field(s) ...`.

A duplicate YAML key is not an error: the later value is used, as PyYAML reads it.

A file of its own reads in three steps, as site.py and vehicle.py do:

    data = load_yaml_mapping(path)
    warn_unknown_fields(ThatFile, data, path)       # ThatFile: a FileModel subclass
    that = validate_file(ThatFile, data, path)      # then that.to_...() for the layer's type

and skygraph.config.schemas.json_schema(ThatFile) is its JSON Schema.
"""

from __future__ import annotations

import math
import types
import typing
from pathlib import Path
from typing import Annotated, Any

import yaml
from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, ValidationError, ValidationInfo, model_validator
from pydantic.fields import FieldInfo
from pydantic_core import PydanticCustomError

from skygraph.errors import ConfigError, warn
from skygraph.frontend.dictionaries import load_dictionary

#: The error type of our own messages (field types and rules); its context holds the message.
OUR_ERROR = "skygraph"


# ---------------------------------------------------------------------------
# files


def require_file(path: Path) -> None:
    """ConfigError unless `path` is an existing regular file."""
    if not path.exists():
        raise ConfigError(path, "no such file")
    if not path.is_file():
        raise ConfigError(path, "not a file")


def load_yaml_mapping(path: Path) -> dict:
    """The top-level mapping of a YAML file; ConfigError if the file is missing, not
    text, malformed (with the line and column), empty or not a mapping."""
    require_file(path)
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError:
        raise ConfigError(path, "not a text file (expected YAML)") from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        problem = getattr(exc, "problem", None) or "invalid syntax"
        raise ConfigError(path, f"malformed YAML{where}: {problem}") from None
    if data is None:
        raise ConfigError(path, "empty file (expected a YAML mapping)")
    if not isinstance(data, dict):
        raise ConfigError(path, f"expected a YAML mapping of fields, got {type(data).__name__}")
    return data


# ---------------------------------------------------------------------------
# the models' base and field types


class FileModel(BaseModel):
    """A mapping of a configuration file. Types are strict (a number is no text, true
    is no number); a field given as null (`sigma:` or `sigma: null`) counts as absent,
    so it takes its default; fields the model does not define are ignored here and
    reported by `warn_unknown_fields`. Each field's docstring is its description, its
    name its title."""

    model_config = ConfigDict(strict=True, frozen=True, extra="ignore", use_attribute_docstrings=True,
                              field_title_generator=lambda name, field: name)

    @model_validator(mode="before")
    @classmethod
    def _null_is_absent(cls, data: Any) -> Any:
        if isinstance(data, dict):
            return {key: value for key, value in data.items() if value is not None}
        return data


def rule_error(message: str, field: str | None = None) -> PydanticCustomError:
    """The error a model's own rule raises, in our words. From a field validator the
    error is about that field; from a model validator `field` names the field it is
    about, as a path from the model (`origin`, `feature_markers[1].id`)."""
    context = {"message": message} if field is None else {"message": message, "field": field}
    return PydanticCustomError(OUR_ERROR, "{message}", context)


def check_dictionary(name: str, info: ValidationInfo, field: str | None = None) -> int:
    """How many markers the dictionary `name` has (a cv2.aruco predefined name, or a
    dictionary file relative to the validation context's `folder`, else the working
    directory); rule_error if there is no such dictionary."""
    folder = (info.context or {}).get("folder", Path("."))
    try:
        dictionary = load_dictionary(name, folder)
    except ValueError as exc:
        raise rule_error(str(exc), field) from None
    return int(dictionary.bytesList.shape[0])


def check_marker_id(marker_id: int, dictionary: str, size: int, field: str | None = None) -> None:
    """rule_error unless `marker_id` is one of the dictionary's (0 to size - 1)."""
    if marker_id >= size:
        raise rule_error(f"expected a marker id of {dictionary}, 0 to {size - 1}, got {marker_id}", field)


def show(value: Any) -> str:
    """A value as an error message quotes it: its repr, cut to 60 characters."""
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


#: A finite number (an integer or a float in the file; true/false are not numbers),
#: read as a float. Bounds go in Field(gt=0), Field(ge=0), Field(le=...) beside it;
#: an upper bound is a length in metres (the message says so).
Number = Annotated[float, Field(strict=True, allow_inf_nan=False)]
#: A whole number >= 0 (a float such as 7.0 is not one).
Integer = Annotated[int, Field(strict=True, ge=0)]
#: Text that is not blank.
Text = Annotated[str, Field(strict=True, pattern=r"\S")]


def vector(length: int):
    """A list of `length` finite numbers, read as a tuple of floats."""

    def check(value: Any) -> tuple[float, ...]:
        if not isinstance(value, (list, tuple)) or len(value) != length:
            raise rule_error(f"expected a list of {length} numbers, got {show(value)}")
        for v in value:
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise rule_error(f"expected {length} finite numbers, got {show(value)}")
        return tuple(float(v) for v in value)

    return Annotated[tuple[(float,) * length], BeforeValidator(check)]


# ---------------------------------------------------------------------------
# validation, errors in our words


def validate_file(model: type[FileModel], data: Any, path: Path, context: dict | None = None) -> FileModel:
    """`model` from `data` (a file's mapping), or ConfigError naming `path`, the field's
    path (`feature_markers[1].id`) and what is wrong, for the first mistake in file
    order. `context` reaches the model's validators (pydantic's validation context)."""
    try:
        return model.model_validate(data, context=context)
    except ValidationError as exc:
        error = exc.errors(include_url=False)[0]
        loc = tuple(error["loc"])
        ctx = error.get("ctx") or {}
        where = field_path(loc)
        if error["type"] == OUR_ERROR and "field" in ctx:
            where = f"{where}.{ctx['field']}" if where else ctx["field"]
        message = error_message(error, field_at(model, loc))
        raise ConfigError(path, f"{where or 'file'}: {message}") from None


def field_path(loc: tuple) -> str:
    """A pydantic location as the error names it: ('feature_markers', 1, 'id') is
    `feature_markers[1].id`."""
    text = ""
    for part in loc:
        text += f"[{part}]" if isinstance(part, int) else (f".{part}" if text else str(part))
    return text


def error_message(error: dict, field: FieldInfo | None) -> str:
    """What is wrong, in our words, for one of pydantic's errors (`field`: the field it
    is about, when known)."""
    kind, value, ctx = error["type"], error.get("input"), error.get("ctx") or {}
    annotation = _without_none(field.annotation) if field is not None else None
    if kind == OUR_ERROR:
        return ctx["message"]
    if kind == "missing":
        return "missing (required)"
    if kind == "float_type":
        return f"expected a number, got {show(value)}"
    if kind == "int_type":
        return f"expected an integer, got {show(value)}"
    if kind == "finite_number":
        return f"expected a finite number, got {value}"
    if kind == "greater_than" and ctx.get("gt") == 0:
        return f"expected a positive number, got {value}"
    if kind == "greater_than_equal":
        noun = "an integer" if annotation is int else "a number"
        return f"expected {noun} >= {ctx['ge']:g}, got {value}"
    if kind == "less_than_equal":
        return f"expected at most {ctx['le']:g} (metres), got {value:g}"
    if kind in ("string_type", "string_pattern_mismatch") or (
            kind == "literal_error" and not (isinstance(value, str) and value.strip())):
        return f"expected a text value, got {show(value)}"
    if kind == "literal_error" and annotation is not None:
        return f"expected one of {', '.join(str(c) for c in typing.get_args(annotation))}, got {value!r}"
    if kind in ("list_type", "tuple_type"):
        return f"expected a list, got {show(value)}"
    if kind in ("model_type", "model_attributes_type", "dict_type"):
        return f"expected a mapping, got {show(value)}"
    if kind == "bool_type":
        return f"expected true or false, got {show(value)}"
    return f"unexpected value {show(value)}"


def field_at(model: type[BaseModel], loc: tuple) -> FieldInfo | None:
    """The field a pydantic location points at, through lists and nested models."""
    field, current = None, model
    for part in loc:
        if isinstance(part, int):
            continue  # an item of the list field before it
        if current is None or part not in current.model_fields:
            return None
        field = current.model_fields[part]
        current = item_model(field)
    return field


def item_model(field: FieldInfo) -> type[BaseModel] | None:
    """The model a field holds, itself or as the items of a list (else None)."""
    annotation = _without_none(field.annotation)
    if typing.get_origin(annotation) in (list, tuple):
        annotation = typing.get_args(annotation)[0]
    return annotation if isinstance(annotation, type) and issubclass(annotation, BaseModel) else None


def _without_none(annotation: Any) -> Any:
    """X for `X | None` (and for X itself)."""
    if typing.get_origin(annotation) in (typing.Union, types.UnionType):
        kept = [a for a in typing.get_args(annotation) if a is not type(None)]
        if len(kept) == 1:
            return kept[0]
    return annotation


# ---------------------------------------------------------------------------
# unknown fields


def unknown_fields(model: type[BaseModel], data: Any, where: str = "") -> list[tuple[str, list[str]]]:
    """(where, sorted names) of every mapping in `data` holding fields `model` does not
    define, the top level first, then the items of each list of models in field order."""
    if not isinstance(data, dict):
        return []
    found = []
    extra = sorted(str(k) for k in data if k not in model.model_fields)
    if extra:
        found.append((where, extra))
    for name, field in model.model_fields.items():
        inner = item_model(field)
        value = data.get(name)
        if inner is None or value is None:
            continue
        path = f"{where}.{name}" if where else name
        if isinstance(value, list):
            for i, item in enumerate(value):
                found += unknown_fields(inner, item, f"{path}[{i}]")
        else:
            found += unknown_fields(inner, value, path)
    return found


def warn_unknown_fields(model: type[BaseModel], data: Any, path: Path) -> None:
    """A warning per mapping of the file with fields the model does not define
    (misspelt ones most often): they are ignored."""
    for where, names in unknown_fields(model, data):
        warn(f"{path}: {where or 'file'}: ignoring unknown field(s) {', '.join(names)}")

