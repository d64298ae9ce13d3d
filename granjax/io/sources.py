"""Where a config's values come from: YAML files and ``--set`` overrides, and `ConfigError` (capabilities X1–X2).

`read_yaml` refuses duplicate keys (PyYAML keeps the last one silently);
`apply_overrides` applies ``key.sub=value`` strings with YAML scalar rules and
remembers which override wrote which key, so that `granjax.io.config`'s
validation names it as the source of a bad value.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any, Iterable, Mapping

import yaml

__all__ = ["ConfigError", "apply_overrides", "parse_override", "read_yaml"]


class ConfigError(ValueError):
    """A config is invalid: names the key path, the source (file or ``--set``) and what is allowed."""

    def __init__(self, message: str, *, key: str = "", source: str = "", allowed: str = ""):
        self.message, self.key, self.source, self.allowed = message, key, source, allowed
        where = f"{source}: " if source else ""
        what = f"key '{key}': " if key else ""
        tail = f" (allowed: {allowed})" if allowed else ""
        super().__init__(f"{where}{what}{message}{tail}")


# --------------------------------------------------------------------------- YAML


class _UniqueKeyLoader(yaml.SafeLoader):
    """SafeLoader that refuses duplicate mapping keys (PyYAML keeps the last one silently)."""


def _construct_mapping(loader, node, deep=False):
    seen = set()
    for key_node, _ in node.value:
        key = loader.construct_object(key_node, deep=deep)
        if key in seen:
            raise ConfigError(f"duplicate key at line {key_node.start_mark.line + 1}", key=str(key),
                              source=str(getattr(loader, "name", "")))
        seen.add(key)
    return yaml.SafeLoader.construct_mapping(loader, node, deep)


_UniqueKeyLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping)


def read_yaml(path: str | Path) -> dict:
    """Read a YAML file (UTF-8) into a dict; an empty file is {}.

    Raises ConfigError on a missing file, a folder, text that is not UTF-8 (naming the
    line and byte) and bad YAML.
    """
    path = Path(path)
    if path.is_dir():
        raise ConfigError("is a folder, not a config file", source=str(path))
    if not path.is_file():
        raise ConfigError("config file not found", source=str(path))
    raw = path.read_bytes()
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as err:
        line = raw[:err.start].count(b"\n") + 1
        raise ConfigError(f"not UTF-8 text: byte 0x{raw[err.start]:02x} at line {line} (offset "
                          f"{err.start}); save the config as UTF-8", source=str(path)) from None
    try:
        loader = _UniqueKeyLoader(text)
        loader.name = str(path)
        try:
            data = loader.get_single_data()
        finally:
            loader.dispose()
    except yaml.YAMLError as err:
        raise ConfigError(f"not valid YAML: {err}", source=str(path)) from err
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"top level must be a mapping of keys, got {type(data).__name__}",
                          source=str(path))
    return data


# --------------------------------------------------------------------------- overrides


def _split_key(key: str) -> list[str]:
    parts = key.split(".")
    if not key or any(not p for p in parts):
        raise ConfigError("empty key segment", key=key, source=f"--set {key}")
    return parts


def parse_override(text: str) -> tuple[list[str], Any]:
    """Parse ``key.sub=value`` into (["key", "sub"], value) with YAML scalar semantics."""
    if "=" not in text:
        raise ConfigError("override must look like key.sub=value", source=f"--set {text}")
    key, raw = text.split("=", 1)
    key = key.strip()
    try:
        value = yaml.safe_load(raw) if raw.strip() else None
    except yaml.YAMLError as err:
        raise ConfigError(f"value is not valid YAML: {err}", key=key, source=f"--set {text}") from err
    return _split_key(key), value


def apply_overrides(data: Mapping, overrides: Iterable[str]) -> tuple[dict, dict]:
    """Apply ``key.sub=value`` overrides to a nested dict (copied).

    A numeric segment indexes a list (``shapes.1.radius=2``). Missing mapping
    levels are created; whether a key exists in the schema is checked by
    `from_dict`. Returns (new data, {key path tuple: "--set ..." source}).
    """
    out = _deepcopy(data)
    sources: dict[tuple, str] = {}
    for text in overrides:
        parts, value = parse_override(text)
        src = f"--set {text}"
        node: Any = out
        for i, part in enumerate(parts):
            last = i == len(parts) - 1
            if isinstance(node, list):
                if not re.fullmatch(r"-?\d+", part) or not -len(node) <= int(part) < len(node):
                    raise ConfigError(f"'{part}' is not an index of a list of {len(node)}",
                                      key=".".join(parts[: i + 1]), source=src)
                part = int(part)
                if last:
                    node[part] = value
                else:
                    node = node[part]
            elif isinstance(node, dict):
                if last:
                    node[part] = value
                else:
                    if not isinstance(node.get(part), (dict, list)):
                        node[part] = {}
                    node = node[part]
            else:
                raise ConfigError("cannot set a sub-key of a scalar value",
                                  key=".".join(parts[: i + 1]), source=src)
        sources[tuple(str(p) for p in parts)] = src
    return out, sources


def _deepcopy(x):
    if isinstance(x, dict):
        return {k: _deepcopy(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_deepcopy(v) for v in x]
    return x
