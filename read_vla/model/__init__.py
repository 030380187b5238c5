"""The READ VLA planner: configuration, heads and the Qwen3-VL model (Sec. 3.3.2)."""

from transformers import AutoConfig, AutoModel

from read_vla.geometry import wrap_angle
from read_vla.statistics import check_statistics, default_statistics, read_statistics, write_statistics

from .action_head import TrajectoryHead, match_proposals, planning_losses
from .configuration_read_vla import ConfigError, ReadVLAConfig
from .field_decoder import RiskFieldDecoder
from .modeling_read_vla import LOSS_PARTS, ReadVLAForPlanning, ReadVLAOutput

AutoConfig.register(ReadVLAConfig.model_type, ReadVLAConfig, exist_ok=True)
AutoModel.register(ReadVLAConfig, ReadVLAForPlanning, exist_ok=True)

__all__ = [
    "LOSS_PARTS",
    "ConfigError",
    "ReadVLAConfig",
    "ReadVLAForPlanning",
    "ReadVLAOutput",
    "RiskFieldDecoder",
    "TrajectoryHead",
    "check_statistics",
    "default_statistics",
    "match_proposals",
    "planning_losses",
    "read_statistics",
    "wrap_angle",
    "write_statistics",
]
