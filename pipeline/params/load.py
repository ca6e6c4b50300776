"""Reading a parameter file: YAML read as YAML 1.2 (as DVC reads it), overlays merged, validated by the schema,
and every error a ParamsError naming the file and the key path."""

from __future__ import annotations

import re
import typing
from pathlib import Path
from typing import Any, ClassVar

import yaml
from pydantic import BaseModel, ValidationError

from pipeline.errors import ParamsError
from pipeline.fsutil import NAME_MAX
from pipeline.params.schema import Params


def _models_in(annotation: Any) -> list[type[BaseModel]]:
    """The schema classes a field's type holds (through Optional, unions, Annotated, lists and dicts)."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return [annotation]
    out: list[type[BaseModel]] = []
    for arg in typing.get_args(annotation):
        out += _models_in(arg)
    return out


def valid_keys(loc: tuple) -> list[str]:
    """The keys the schema allows where an unknown key at `loc` (its parents' path) was found."""
    models: list[type[BaseModel]] = [Params]
    for part in loc:
        if isinstance(part, int):
            continue  # a list element: the same classes (their lists' element types are in _models_in)
        fields = [m.model_fields[part] for m in models if part in m.model_fields]
        if fields:
            models = [m for f in fields for m in _models_in(f.annotation)]
        # else a dict's free key (a stream's name): the classes of its values stand
    return sorted({key for m in models for key in m.model_fields})


def _format_errors(source: str, error: ValidationError) -> str:
    lines = [f"{source}: invalid parameters"]
    for item in error.errors():
        path = ".".join(str(part) for part in item["loc"]) or "(top level)"
        message = item["msg"]
        if item["type"] == "extra_forbidden":
            message = "unknown key (check its spelling and section)"
            keys = valid_keys(tuple(item["loc"][:-1]))
            if keys:
                message += f"; valid keys here: {', '.join(keys)}"
        got = item.get("input")
        if isinstance(got, dict):  # a whole section: its key path says which; the error says what is wrong
            lines.append(f"  {path}: {message}")
            continue
        shown = repr(got)
        shown = shown if len(shown) <= 120 else shown[:117] + "..."
        lines.append(f"  {path}: {message} (got {shown})")
    return "\n".join(lines)


# keys whose values name files or folders (or become folder names: a model's name): each path component
# must fit a filesystem's 255 bytes, refused here with the key path instead of an OSError at the first open
PATH_KEYS = {"file", "files", "episodes", "episodes_dir", "root", "dir", "path", "model", "dataset", "name"}
PATH_SUFFIXES = ("_dir", "_file", "_path", "_root", "_files")
NAME_MAX_BYTES = NAME_MAX  # one limit, fsutil's (the outputs' checks use it too)


def check_path_lengths(raw: object, source: str = "params", key: str = "", under_path: bool = False) -> None:
    """Refuse a path-valued key (PATH_KEYS, or a name ending in _dir, _file, ...) with a component longer
    than NAME_MAX_BYTES, naming the key path (`ingest.episodes[3]`)."""
    if isinstance(raw, dict):
        for name, value in raw.items():
            # under a path key, a mapping's values are paths too (`files: {circle_00: ...}`)
            is_path = under_path or str(name) in PATH_KEYS or str(name).endswith(PATH_SUFFIXES)
            check_path_lengths(value, source, f"{key}.{name}" if key else str(name), is_path)
    elif isinstance(raw, list):
        for index, value in enumerate(raw):
            check_path_lengths(value, source, f"{key}[{index}]", under_path)
    elif under_path and isinstance(raw, str):
        longest = max(raw.split("/"), key=lambda part: len(part.encode()))
        if len(longest.encode()) > NAME_MAX_BYTES:
            raise ParamsError(
                f"{source}: {key}: the path component {longest[:40]}... is {len(longest.encode())} bytes long; "
                f"a filesystem allows {NAME_MAX_BYTES}: choose a shorter name"
            )


def parse_params(raw: dict, source: str = "params") -> Params:
    check_path_lengths(raw, source)
    try:
        return Params.model_validate(raw)
    except ValidationError as error:
        raise ParamsError(_format_errors(source, error)) from None


# A params file is a few kB; beyond these it is not one (or it is an alias bomb: a few lines that expand into
# billions of nodes, which PyYAML builds lazily and pydantic would then walk).
MAX_PARAMS_BYTES = 1 << 20
MAX_YAML_NODES = 200_000

_FLOAT_TAG = "tag:yaml.org,2002:float"
_INT_TAG = "tag:yaml.org,2002:int"
_BOOL_TAG = "tag:yaml.org,2002:bool"


class _ParamsLoader(yaml.SafeLoader):
    """PyYAML's SafeLoader with YAML 1.2 core-schema scalars, and refusals for duplicate keys and for
    documents that expand beyond MAX_YAML_NODES.

    PyYAML implements YAML 1.1, where `2.0e4` (no dot-less exponent sign) is a string, `yes`/`no`/`on`/`off`
    are bools, `1_000` and `1:30` are ints and `010` is octal; dvc (ruamel.yaml) reads the same file as YAML 1.2.
    These resolvers make both read the same values: floats and ints as the 1.2 core schema writes them, and
    only true/false as bools (anything else stays a string, and a string where a number is expected is refused).
    """

    yaml_implicit_resolvers: ClassVar[dict] = {
        first: [(tag, regexp) for tag, regexp in resolvers if tag not in (_FLOAT_TAG, _INT_TAG, _BOOL_TAG)]
        for first, resolvers in yaml.SafeLoader.yaml_implicit_resolvers.items()
    }

    def construct_mapping(self, node, deep=False):
        seen: dict = {}
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=True)
            try:
                duplicate = key in seen
            except TypeError:
                raise yaml.constructor.ConstructorError(
                    None, None, f"unhashable key {key!r}", key_node.start_mark
                ) from None
            if duplicate:
                raise yaml.constructor.ConstructorError(
                    None,
                    None,
                    f"duplicate key {key!r} (first at line {seen[key].line + 1}); the last would silently win",
                    key_node.start_mark,
                )
            seen[key] = key_node.start_mark
        return super().construct_mapping(node, deep=deep)

    def get_single_data(self):
        node = self.get_single_node()
        if node is None:
            return None
        _check_expansion(node)
        return self.construct_document(node)


_ParamsLoader.add_implicit_resolver(
    _BOOL_TAG, re.compile(r"^(?:true|True|TRUE|false|False|FALSE)$"), list("tTfF")
)
_ParamsLoader.add_implicit_resolver(_INT_TAG, re.compile(r"^[-+]?[0-9]+$"), list("-+0123456789"))
# decimal, as YAML 1.2 reads `010` (PyYAML's own constructor takes a leading 0 for octal)
_ParamsLoader.add_constructor(_INT_TAG, lambda loader, node: int(loader.construct_scalar(node), 10))
_ParamsLoader.add_implicit_resolver(
    _FLOAT_TAG,
    re.compile(
        r"^(?:[-+]?(?:\.[0-9]+|[0-9]+(?:\.[0-9]*)?)(?:[eE][-+]?[0-9]+)?"
        r"|[-+]?\.(?:inf|Inf|INF)|\.(?:nan|NaN|NAN))$"
    ),
    list("-+0123456789."),
)


def _check_expansion(root) -> None:
    """Count the nodes the document expands to, aliases followed (memoised, so the count itself is cheap)."""
    sizes: dict[int, int] = {}

    def size(node) -> int:
        key = id(node)
        if key in sizes:
            return sizes[key]
        sizes[key] = MAX_YAML_NODES + 1  # a recursive alias counts as unbounded
        if isinstance(node, yaml.MappingNode):
            total = 1 + sum(size(k) + size(v) for k, v in node.value)
        elif isinstance(node, yaml.SequenceNode):
            total = 1 + sum(size(item) for item in node.value)
        else:
            total = 1
        sizes[key] = min(total, MAX_YAML_NODES + 1)
        return sizes[key]

    if size(root) > MAX_YAML_NODES:
        raise yaml.constructor.ConstructorError(
            None,
            None,
            f"the document expands to more than {MAX_YAML_NODES:,d} values through its aliases (an alias bomb?)",
            root.start_mark,
        )


def _yaml_error_line(error: yaml.YAMLError) -> str:
    """PyYAML's multi-line message as one line: what is wrong, and where."""
    problem = getattr(error, "problem", None) or str(error).splitlines()[0]
    mark = getattr(error, "problem_mark", None) or getattr(error, "context_mark", None)
    if mark is None and isinstance(error, yaml.reader.ReaderError):
        return f"character {error.character!r} at byte {error.position} is not allowed in YAML"
    where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
    return f"{problem}{where}"


def read_yaml(path: Path | str) -> object:
    """A params file as Python values, read as YAML 1.2 would be (see _ParamsLoader); ParamsError naming the
    file for a binary, non-UTF-8, oversized or malformed file, a duplicate key or an alias bomb."""
    path = Path(path)
    if not path.is_file():
        raise ParamsError(f"{path}: parameter file not found")
    size = path.stat().st_size
    if size > MAX_PARAMS_BYTES:
        raise ParamsError(f"{path}: {size:,d} bytes is not a parameter file (at most {MAX_PARAMS_BYTES:,d})")
    data = path.read_bytes()
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as error:
        raise ParamsError(
            f"{path}: not a UTF-8 text file (byte {error.start}: {data[error.start : error.start + 1]!r})"
        ) from None
    if "\x00" in text:
        raise ParamsError(f"{path}: a binary file (NUL byte at {text.index(chr(0))}), not YAML")
    try:
        return yaml.load(text, Loader=_ParamsLoader)
    except yaml.YAMLError as error:
        raise ParamsError(f"{path}: not valid YAML: {_yaml_error_line(error)}") from None
    except RecursionError:
        raise ParamsError(f"{path}: not valid YAML: nested too deeply") from None


OVERLAY_KEY = "overlay_of"  # a parameter file that names another holds only what differs from it


def merge_overlay(base: object, overlay: object) -> object:
    """`overlay` put over `base`: mappings merge key by key, lists of mappings of the same length merge item
    by item (so `links: [{elements: 2}, {elements: 2}]` changes one key of each link), anything else is
    replaced. Neither argument is modified."""
    if isinstance(base, dict) and isinstance(overlay, dict):
        out = dict(base)
        for key, value in overlay.items():
            out[key] = merge_overlay(base[key], value) if key in base else value
        return out
    if (
        isinstance(base, list)
        and isinstance(overlay, list)
        and len(base) == len(overlay)
        and all(isinstance(item, dict) for item in base + overlay)
    ):
        return [merge_overlay(b, o) for b, o in zip(base, overlay, strict=True)]
    return overlay


def load_raw(path: Path | str, _seen: tuple[Path, ...] = ()) -> dict:
    """The parameter mapping of one file (read_yaml); a file with `overlay_of: OTHER.yaml` (relative to
    itself) is that file with these values put over it (`merge_overlay`), so a small variant cannot drift
    from its base."""
    path = Path(path)
    raw = read_yaml(path)
    if not isinstance(raw, dict):
        raise ParamsError(
            f"{path}: expected a mapping of sections at the top level, got {type(raw).__name__}"
        )
    if OVERLAY_KEY in raw:
        base_name = raw.pop(OVERLAY_KEY)
        if not isinstance(base_name, str):
            raise ParamsError(f"{path}: {OVERLAY_KEY} must be a file name, got {base_name!r}")
        base_path = path.parent / base_name
        if base_path.resolve() in _seen or base_path.resolve() == path.resolve():
            raise ParamsError(f"{path}: {OVERLAY_KEY}: {base_name} overlays itself (a cycle)")
        raw = merge_overlay(load_raw(base_path, (*_seen, path.resolve())), raw)
    return raw


def load_params(path: Path | str = "params.yaml") -> Params:
    """Read and validate params.yaml (or an overlay of it); raises ParamsError naming the file and every
    bad key path."""
    return parse_params(load_raw(path), str(path))


# ---- the one set of defaults ---------------------------------------------------------------------------


def _section_model(annotation) -> type | None:
    """The params model class an annotation holds (X, or X | None), else None."""
    import typing

    from pydantic import BaseModel

    for candidate in (annotation, *typing.get_args(annotation)):
        if isinstance(candidate, type) and issubclass(candidate, BaseModel):
            return candidate
    return None


def _plain(value: object) -> object:
    from pydantic import BaseModel

    if isinstance(value, BaseModel):
        return value.model_dump(mode="json")
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    return value


def default_rows(model: type | None = None, prefix: str = "") -> list[tuple[str, str, str]]:
    """(key path, default as JSON or '(required)', type) for every key of the schema, sections expanded.
    These are the values a key takes when a file leaves it out; tests/test_defaults.py checks that each
    equals params.yaml's, so writing a key with params.yaml's value and leaving it out are the same."""
    import json

    from pydantic_core import PydanticUndefined

    model = model or Params
    rows = []
    for name, info in model.model_fields.items():
        key = f"{prefix}{name}"
        section = _section_model(info.annotation)
        default = (
            info.get_default(call_default_factory=True)
            if info.default is not PydanticUndefined or info.default_factory
            else PydanticUndefined
        )
        if section is not None and (
            default is None or default is PydanticUndefined or _section_model(type(default))
        ):
            rows.extend(default_rows(section, key + "."))
            continue
        shown = (
            "(required)" if default is PydanticUndefined else json.dumps(_plain(default), ensure_ascii=False)
        )
        kind = getattr(info.annotation, "__name__", None) or str(info.annotation).replace("typing.", "")
        rows.append((key, shown, kind))
    return rows


def defaults_table() -> list[str]:
    """`flexid params --defaults`: every key's default (params.yaml's), one line each."""
    rows = default_rows()
    width = max(len(key) for key, _, _ in rows)
    return [f"{key:<{width}}  {shown}" for key, shown, _ in rows]


_REQUIRED = object()


def describe(params_path: Path, defaults: bool = False) -> list[str]:
    """`flexid params`: the defaults table (`--defaults`), or the keys where a parameter file (validated
    first) differs from the defaults, with both values."""
    if defaults:
        return defaults_table()
    params = load_params(params_path)
    lines = [f"{params_path}: valid; keys that differ from the defaults (flexid params --defaults):"]

    def walk(value, default, key: str) -> None:
        from pydantic import BaseModel

        if default is _REQUIRED:  # a key without a default: the file must give it
            return
        if isinstance(value, BaseModel) and isinstance(default, BaseModel) and type(value) is type(default):
            for name in type(value).model_fields:
                walk(
                    getattr(value, name), getattr(default, name, _REQUIRED), f"{key}.{name}" if key else name
                )
        elif isinstance(value, BaseModel) and default is None:
            walk(value, type(value).model_construct(), key)
        elif _plain(value) != _plain(default):
            lines.append(f"  {key}: {_plain(value)!r} (default {_plain(default)!r})")

    walk(params, Params.model_construct(), "")
    return lines
