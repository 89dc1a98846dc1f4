"""Config system: packaged YAML presets, ``_base_`` inheritance, dotted overrides (loader.py), one schema (schema.py)."""
from .errors import ConfigError, ConfigKeyError
from .loader import (
    Config,
    apply_overrides,
    check_value,
    config_from_dict,
    list_presets,
    load_config,
    preset_descriptions,
    preset_path,
    save_config,
    validate_config,
)

__all__ = [
    "Config",
    "ConfigError",
    "ConfigKeyError",
    "apply_overrides",
    "check_value",
    "config_from_dict",
    "list_presets",
    "load_config",
    "preset_descriptions",
    "preset_path",
    "save_config",
    "validate_config",
]
