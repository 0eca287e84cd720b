"""Shared by the method configs (lstm.py, neural_ode.py, no_dyn.py, leaky_decoder.py).

Each method config takes the name of a dataset config after a colon and changes only
what makes the method, so every row of a table shares its data, backbone and budget:

    python -m experiments.run --config=experiments/configs/lstm.py:nu_cube --workdir=runs/nu_cube_lstm
"""

import importlib

import ml_collections

BASE_CONFIGS = (
    "default",
    "uniform_cube",
    "uniform_prism",
    "nu_cube",
    "nu_prism",
    "quickstart",
    "cpu",
    "test",
)


def base_config(name: str) -> ml_collections.ConfigDict:
    """The config of ``experiments/configs/<name>.py``; ``<name>/<arg>`` passes ``arg`` to it.

    ``lstm.py:cpu/nu_cube`` is the LSTM over ``cpu.py:nu_cube``.

    Raises:
      ValueError: ``name`` is not one of `BASE_CONFIGS`.
    """
    name = name or "uniform_cube"
    name, _, argument = name.partition("/")
    if name not in BASE_CONFIGS:
        raise ValueError(f"the config after ':' must be one of {BASE_CONFIGS} (optionally '/<arg>'), got {name!r}")
    module = importlib.import_module(f"experiments.configs.{name}")
    return module.get_config(argument) if argument else module.get_config()
