"""YAML files with line numbers, so that errors can say ``file:line: field: what``."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml


class ConfigError(ValueError):
    """A file that cannot be used; the message is one line naming file, line and field."""


class LocatedYaml:
    """Parsed YAML plus a map from field paths ("a.b[2]") to 1-based line numbers."""

    def __init__(self, path: str | Path):
        self.path = str(path)
        try:
            text = Path(path).read_text()
        except OSError as exc:
            raise ConfigError(f"{self.path}: cannot read: {exc.strerror}") from None
        try:
            node = yaml.compose(text, Loader=yaml.SafeLoader)
            self.data: Any = yaml.safe_load(text)
        except yaml.YAMLError as exc:
            mark = getattr(exc, "problem_mark", None)
            line = f":{mark.line + 1}" if mark is not None else ""
            problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
            raise ConfigError(f"{self.path}{line}: invalid YAML: {problem}") from None
        self.lines: dict[str, int] = {}
        if node is not None:
            self._index(node, "")

    def _index(self, node, prefix: str) -> None:
        self.lines[prefix] = node.start_mark.line + 1
        if isinstance(node, yaml.MappingNode):
            for key, value in node.value:
                name = f"{prefix}.{key.value}" if prefix else str(key.value)
                self._index(value, name)
                self.lines[name] = key.start_mark.line + 1
        elif isinstance(node, yaml.SequenceNode):
            for k, item in enumerate(node.value):
                self._index(item, f"{prefix}[{k}]")

    def where(self, field: str) -> str:
        """``file:line: field`` for a field path (nearest known parent's line)."""
        probe = field
        while probe and probe not in self.lines:
            cut = max(probe.rfind("."), probe.rfind("["))
            probe = probe[:cut] if cut > 0 else ""
        line = self.lines.get(probe)
        return f"{self.path}:{line}: {field}" if line else f"{self.path}: {field}"

    def error(self, field: str, message: str) -> ConfigError:
        return ConfigError(f"{self.where(field)}: {message}")
