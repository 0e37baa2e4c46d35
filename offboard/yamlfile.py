"""YAML files with line numbers; moved to offboard/core/configfile.py (issue 10); shim removed in the final pass."""

from .core.configfile import ConfigError, LocatedYaml  # noqa: F401
