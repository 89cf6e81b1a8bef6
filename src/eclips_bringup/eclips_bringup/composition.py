"""The loop's nodes built in one process, from the same parameter file as the processes.

Tests and notebooks spin this composition in an executor; ``eclips_loop`` runs the
same nodes as separate processes.
"""
from __future__ import annotations

from rclpy.parameter import Parameter, parameter_dict_from_yaml_file


def node_parameters(params_file: str, node_name: str, overrides: dict | None = None) -> list[Parameter]:
    """Parameters of ``node_name`` in ``params_file``, with ``overrides`` applied on top."""
    messages = parameter_dict_from_yaml_file(params_file, target_nodes=[node_name])
    values = {name: Parameter.from_parameter_msg(msg).value for name, msg in messages.items()}
    values.update(overrides or {})
    return [Parameter(name, value=value) for name, value in values.items()]


def compose(context, params_file: str, overrides: dict | None = None) -> list:
    """Build telescope, WFS, RTC and DM nodes on ``context``.

    Parameters
    ----------
    overrides : dict, optional
        ``{node_name: {parameter: value}}`` applied over the file.
    """
    from eclips_disturbance.telescope_node import TelescopeNode
    from eclips_dm.dm_node import DmNode
    from eclips_rtc.rtc_node import RtcNode
    from eclips_wfs.wfs_node import WfsNode
    overrides = overrides or {}
    return [cls(context=context, parameter_overrides=node_parameters(params_file, name, overrides.get(name)))
            for name, cls in (("telescope", TelescopeNode), ("wfs", WfsNode), ("rtc", RtcNode), ("dm", DmNode))]
