"""Hydra configuration files for ``mpcot train`` (installed as ``mpcot_rl.configs``)."""
