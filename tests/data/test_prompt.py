"""The prompt text is the same for training rows and the planner, and reads as read_vla/data/prompt.py shows."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from read_vla.data.prompt import build_messages, format_ego_state, format_user_text, render_prompt
from read_vla.testing import make_tiny_processor


def test_ego_state_sentence():
    assert format_ego_state([5.2, 0.4], [0.3, 0.0]) == "Ego: 5.2 m/s, accel 0.3 m/s^2."
    assert format_ego_state((12.04, 0.0), (-1.55, 3.0)) == "Ego: 12.0 m/s, accel -1.6 m/s^2."  # forward parts
    minus_zero = (np.float32(-0.01), np.float32(0.0))
    assert format_ego_state(minus_zero, torch.tensor([-0.04, 2.0])) == "Ego: 0.0 m/s, accel 0.0 m/s^2."


def test_user_text_joins_command_ego_state_and_instruction():
    assert (
        format_user_text("turn left", (5.2, 0), (0.3, 0))
        == "Command: turn left. Ego: 5.2 m/s, accel 0.3 m/s^2."
    )
    assert format_user_text("go straight", (3.0, 0), (0.0, 0), "  Stop at the line. ") == (
        "Command: go straight. Ego: 3.0 m/s, accel 0.0 m/s^2. Stop at the line."
    )
    text = format_user_text("turn right", (3.0, 0), (0.0, 0), "   ")
    assert text == "Command: turn right. Ego: 3.0 m/s, accel 0.0 m/s^2."


def test_messages_hold_system_image_text_and_placeholders():
    messages = build_messages(
        "turn left", (5.2, 0), (0.3, 0), num_risk_tokens=2, num_queries=1, system_prompt="S."
    )
    assert [m["role"] for m in messages] == ["system", "user", "assistant"]
    assert messages[1]["content"][0] == {"type": "image"}
    assert messages[1]["content"][1]["text"] == "Command: turn left. Ego: 5.2 m/s, accel 0.3 m/s^2."
    assert messages[2]["content"][0]["text"] == "<|risk_0|><|risk_1|><|traj_0|>"
    replaced = build_messages(
        "turn left", (0, 0), (0, 0), 1, 1, instruction="ignored", prompt="Whole prompt."
    )
    assert replaced[1]["content"] == [{"type": "image"}, {"type": "text", "text": "Whole prompt."}]
    assert [m["role"] for m in build_messages("turn left", (0, 0), (0, 0), 1, 1, system_prompt=None)] == [
        "user",
        "assistant",
    ]
    with pytest.raises(ValueError, match="num_queries must be a positive integer"):
        build_messages("turn left", (0, 0), (0, 0), 1, 0)


def test_render_keeps_the_assistant_turn_open():
    processor = make_tiny_processor()
    text = render_prompt(
        processor, build_messages("turn right", (1.0, 0), (0.0, 0), 1, 2, system_prompt="Plan.")
    )
    assert text == (
        "<|im_start|>system\nPlan.<|im_end|>\n<|im_start|>user\n<|vision_start|><|image_pad|><|vision_end|>"
        "Command: turn right. Ego: 1.0 m/s, accel 0.0 m/s^2.<|im_end|>\n<|im_start|>assistant\n"
        "<|risk_0|><|traj_0|><|traj_1|>"
    )
