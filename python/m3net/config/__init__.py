"""Config system: packaged YAML presets, ``_base_`` inheritance, dotted overrides (see loader.py)."""
from .loader import (
    Config,
    ConfigError,
    ConfigKeyError,
    apply_overrides,
    config_from_dict,
    list_presets,
    load_config,
    preset_path,
    save_config,
)

__all__ = [
    "Config",
    "ConfigError",
    "ConfigKeyError",
    "apply_overrides",
    "config_from_dict",
    "list_presets",
    "load_config",
    "preset_path",
    "save_config",
]
