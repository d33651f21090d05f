"""The scene-flow networks, one module each, every one registered by its own ``register(Config, Model)``
(deltaflow/models/registry.py imports every module of this package): ΔFlow (deltaflow.py), Flow4D, DeFlow,
DeFlow++, FastFlow3D, SSF, NSFP and ego-motion flow."""
