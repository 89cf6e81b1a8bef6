"""The loop's nodes built in the caller's process and context, from a run's parameter file.

Tests and notebooks spin this composition in an executor of their own;
``eclips_loop`` runs the same nodes in the processes of the run's deployment.
"""
from __future__ import annotations

import yaml
from rclpy.parameter import Parameter


def node_parameters(params_file: str, node_name: str, overrides: dict | None = None) -> list[Parameter]:
    """Parameters of ``node_name`` in ``params_file`` (its ``/**`` section, then its own), with ``overrides``.

    Read with PyYAML rather than ``rclpy.parameter.parameter_dict_from_yaml_file``,
    which turns a float such as 1e-06 into the string '1e-06'.
    """
    with open(params_file) as handle:
        sections = yaml.safe_load(handle) or {}
    values = {}
    for key in ("/**", node_name, f"/{node_name}"):
        values.update((sections.get(key) or {}).get("ros__parameters") or {})
    values.update(overrides or {})
    return [Parameter(name, value=value) for name, value in values.items()]


def compose(context, params_file: str, overrides: dict | None = None) -> list:
    """Build telescope, WFS, RTC and DM nodes on ``context``.

    Parameters
    ----------
    overrides : dict, optional
        ``{node_name: {parameter: value}}`` applied over the file.
    """
    from .container import node_class
    from .nodes import LOOP_NODES
    overrides = overrides or {}
    return [node_class(spec.name)(context=context,
                                  parameter_overrides=node_parameters(params_file, spec.name, overrides.get(spec.name)))
            for spec in LOOP_NODES]
