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

A key given twice in one mapping is an error naming the key and both lines (PyYAML
would silently keep the last value, OpenCV's FileStorage the first).

Messages never quote a file's content beyond a key that is a name (`quoted_key`): a
wrong file given as a configuration (`--params /etc/shadow`) must not have its lines
echoed to the terminal or into a run's records. A malformed file is named with its
line and column and PyYAML's description of the problem, without the text found.

A file of its own reads in three steps, as site.py and vehicle.py do:

    data = load_yaml_mapping(path)
    warn_unknown_fields(ThatFile, data, path)       # ThatFile: a FileModel subclass
    that = validate_file(ThatFile, data, path)      # then that.to_...() for the layer's type

and skygraph.config.schemas.json_schema(ThatFile) is its JSON Schema.
"""

from __future__ import annotations

import json
import math
import re
import types
import typing
from pathlib import Path
from typing import Annotated, Any, Sequence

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


#: A key a message may quote: a short name as configuration files use them.
_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_.\-]{0,63}")


def quoted_key(key: Any, quotes: bool = False) -> str:
    """A mapping key as a message may show it: the key itself when it is a short name
    (letters, digits, _ . -; in quotes with `quotes`), else only what kind of key it is,
    so that no other text of a file reaches a message."""
    if isinstance(key, str) and _NAME.fullmatch(key):
        return repr(key) if quotes else key
    return "a key that is not a name" if isinstance(key, str) else f"a {type(key).__name__} key"


class DuplicateKeyError(yaml.YAMLError):
    """A mapping of a YAML file gives one key twice."""

    def __init__(self, key: Any, first_line: int, second_line: int):
        super().__init__(f"{quoted_key(key)} given twice (lines {first_line} and {second_line})")
        self.key, self.first_line, self.second_line = key, first_line, second_line


class UniqueKeyLoader(yaml.SafeLoader):
    """PyYAML's safe loader, refusing a key given twice in one mapping (DuplicateKeyError)."""


def _construct_unique_mapping(loader: UniqueKeyLoader, node: yaml.MappingNode, deep: bool = False) -> dict:
    seen: dict[Any, int] = {}
    for key_node, _ in node.value:
        if key_node.tag == "tag:yaml.org,2002:merge":
            continue  # `<<: *anchor`: its keys may be overridden, as YAML's merge says
        key = loader.construct_object(key_node, deep=True)
        line = key_node.start_mark.line + 1
        try:
            if key in seen:
                raise DuplicateKeyError(key, seen[key], line)
            seen[key] = line
        except TypeError:
            continue  # an unhashable key: construct_mapping names it
    return loader.construct_mapping(node, deep=deep)


UniqueKeyLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_unique_mapping)

#: 'text' PyYAML quotes from the file in a problem (an alias, a tag), as opposed to a
#: token name ('<scalar>'), one character (':') or its escape ('\\t').
_QUOTED_TEXT = re.compile(r"'(?!<)(?!\\.')[^'\s]{2,}'")


def yaml_problem(exc: yaml.YAMLError) -> str:
    """PyYAML's error as `line L, column C: problem`, the text it quotes from the file
    replaced by '...'."""
    if isinstance(exc, DuplicateKeyError):
        return f"line {exc.second_line}: {exc}"
    mark = getattr(exc, "problem_mark", None)
    where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
    problem = _QUOTED_TEXT.sub("'...'", getattr(exc, "problem", None) or "invalid syntax")
    return f"malformed YAML{where}: {problem}"


def load_yaml_mapping(path: Path) -> dict:
    """The top-level mapping of a YAML file; ConfigError if the file is missing, not
    text, malformed (with the line and column), gives a key twice in one mapping,
    is empty or not a mapping."""
    require_file(path)
    try:
        data = yaml.load(path.read_text(encoding="utf-8"), Loader=UniqueKeyLoader)
    except UnicodeDecodeError:
        raise ConfigError(path, "not a text file (expected YAML)") from None
    except yaml.YAMLError as exc:
        raise ConfigError(path, yaml_problem(exc)) from None
    if data is None:
        raise ConfigError(path, "empty file (expected a YAML mapping)")
    if not isinstance(data, dict):
        raise ConfigError(path, f"expected a YAML mapping of fields, got {type(data).__name__}")
    return data


def load_json_mapping(path: Path) -> dict:
    """The top-level object of a JSON file, as `load_yaml_mapping` reads YAML: ConfigError
    if the file is missing, not UTF-8, malformed (line and column, nothing of its text),
    gives a key twice in one object, or is not an object."""
    require_file(path)

    def unique(pairs: list[tuple[str, Any]]) -> dict:
        keys = [k for k, _ in pairs]
        for i, key in enumerate(keys):
            if key in keys[:i]:
                raise ConfigError(path, f"{quoted_key(key)} given twice in one object")
        return dict(pairs)

    try:
        data = json.loads(path.read_text(encoding="utf-8"), object_pairs_hook=unique)
    except UnicodeDecodeError:
        raise ConfigError(path, "not a text file (expected JSON)") from None
    except json.JSONDecodeError as exc:
        raise ConfigError(path, f"malformed JSON at line {exc.lineno}, column {exc.colno}: {exc.msg}") from None
    if not isinstance(data, dict):
        raise ConfigError(path, f"expected a JSON object of fields, got {type(data).__name__}")
    return data


def key_line(path: Path, key: str, occurrence: int = 1) -> int | None:
    """The line (1-based) of the `occurrence`-th line of a text file that starts
    (after indentation) with `key:`, or None: for messages about files read by a
    parser that gives no lines (OpenCV's FileStorage)."""
    try:
        lines = path.read_text(encoding="utf-8", errors="replace").splitlines()
    except OSError:
        return None
    pattern = re.compile(rf"\s*{re.escape(key)}\s*:")
    found = 0
    for number, line in enumerate(lines, start=1):
        if pattern.match(line):
            found += 1
            if found == occurrence:
                return number
    return None


def refuse_duplicate_keys(path: Path, keys: Sequence[str], where: str = "") -> None:
    """ConfigError naming the first key given twice among `keys` (a FileStorage node's
    keys(), which lists a repeated key twice where getNode() reads only the first)."""
    seen: set[str] = set()
    for key in keys:
        if key in seen:
            line = key_line(path, key, occurrence=2) if not where else None
            at = f"line {line}: " if line else ""
            inside = f"{where}: " if where else ""
            raise ConfigError(path, f"{at}{inside}{quoted_key(key)} given twice (OpenCV would read the first)")
        seen.add(key)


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
        shown = [quoted_key(name) for name in names]
        named = [name for name, text in zip(names, shown) if name == text]
        others = len(names) - len(named)
        listed = ", ".join(named + ([f"{others} key(s) that are not names"] if others else []))
        warn(f"{path}: {where or 'file'}: ignoring unknown field(s) {listed}")

