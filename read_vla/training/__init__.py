"""Library code of the training recipe: configuration, optimizer groups and schedule, data order,
checkpoints and graceful stop. Deciding to build data, make a tiny model or run evaluation is the
recipe's (``recipes/train_vla.py`` and ``recipes/train_inputs.py``)."""

from .checkpoint import CheckpointError, find_resume_checkpoint, load_checkpoint, save_checkpoint
from .config import ConfigError, TrainingConfig, load_config
from .optim import build_param_groups, lr_multiplier, make_optimizer, make_scheduler
from .sampling import StreamBatchSampler
from .signals import StopRequest

__all__ = [
    "CheckpointError",
    "ConfigError",
    "StopRequest",
    "StreamBatchSampler",
    "TrainingConfig",
    "build_param_groups",
    "find_resume_checkpoint",
    "load_checkpoint",
    "load_config",
    "lr_multiplier",
    "make_optimizer",
    "make_scheduler",
    "save_checkpoint",
]
