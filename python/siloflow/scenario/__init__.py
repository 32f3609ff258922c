"""Scenarios: the schema (every key and its default), ``--set`` overrides and the built-ins.

    >>> from siloflow.scenario import load_scenario
    >>> load_scenario("spot-quick").model
    'spot'
"""

from siloflow.scenario.files import builtin_dir, builtin_names, load_scenario, read_toml
from siloflow.scenario.overrides import apply_overrides, parse_override
from siloflow.scenario.schema import Scenario, validate

__all__ = ["Scenario", "apply_overrides", "builtin_dir", "builtin_names", "load_scenario",
           "parse_override", "read_toml", "validate"]
