"""read_vla: fine-tune Qwen3-VL into a driving planner with a learned, continuous risk field (READ)."""

__version__ = "0.1.0"
