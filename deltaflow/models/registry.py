"""Model registry: config ``name`` → (config class, model class). One place knows every model.

Adding a model is one step: a module in ``deltaflow/models/networks/`` that ends with
``register(MyConfig, MyModel)``. Every module of that package is imported on first use of the registry,
and the name is the config's own ``name`` default, so nothing else lists the models.
"""
from __future__ import annotations

import importlib
import pkgutil
from typing import Any

from deltaflow.config import ConfigError, validate

NETWORKS_PACKAGE = "deltaflow.models.networks"

_REGISTRY: dict[str, tuple[type, type]] = {}
_loaded = False


def register(config_cls: type, model_cls: type) -> None:
    """Register ``model_cls`` under its config's ``name`` (the default of the config's ``name`` field)."""
    field = getattr(config_cls, "model_fields", {}).get("name")
    name = getattr(field, "default", None)
    if not isinstance(name, str):
        raise TypeError(f"{config_cls.__name__} needs a `name` field with a string default (the registry key)")
    _REGISTRY[name] = (config_cls, model_cls)


def _ensure_builtin() -> None:
    # Imported here so that `import deltaflow` stays light; each network module calls register() at import.
    global _loaded
    if _loaded:
        return
    package = importlib.import_module(NETWORKS_PACKAGE)
    for info in sorted(pkgutil.iter_modules(package.__path__), key=lambda m: m.name):
        importlib.import_module(f"{NETWORKS_PACKAGE}.{info.name}")
    _loaded = True


def model_names() -> list[str]:
    _ensure_builtin()
    return sorted(_REGISTRY)


def config_class(name: str) -> type | None:
    """The config class registered under ``name`` (None if unknown)."""
    _ensure_builtin()
    entry = _REGISTRY.get(name)
    return None if entry is None else entry[0]


def build_config(data: dict[str, Any]):
    _ensure_builtin()
    name = data.get("name")
    if name not in _REGISTRY:
        raise ConfigError(f"model.name must be one of {sorted(_REGISTRY)}, got {name!r}")
    return validate(_REGISTRY[name][0], data, f"model ({name})")


def build_model(config):
    _ensure_builtin()
    return _REGISTRY[config.name][1](config)
