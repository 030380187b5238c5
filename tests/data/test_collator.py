"""The collator: image tokens, placeholder order, padding sides, targets, and clear refusals."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from PIL import Image

from read_vla.conventions import add_placeholder_tokens
from read_vla.data.collator import MissingPlaceholderTokensError, ReadVLACollator, RowInputs, row_inputs
from read_vla.testing import make_tiny_processor
from tests.data.test_records import straight_trajectory

NUM_RISK, NUM_QUERIES = 4, 2


@pytest.fixture(scope="module")
def processor():
    processor = make_tiny_processor()
    add_placeholder_tokens(processor.tokenizer, NUM_RISK, NUM_QUERIES)
    return processor


def scene(width: int = 256, height: int = 128, **overrides) -> dict:
    row = {
        "token": "scene",
        "image": Image.fromarray(np.full((height, width, 3), 128, dtype=np.uint8)),
        "command": "turn left",
        "instruction": "",
        "prompt": "",
        "ego_velocity": np.array([5.2, 0.1], dtype=np.float32),
        "ego_acceleration": np.array([0.3, 0.0], dtype=np.float32),
        "trajectory": np.array(straight_trajectory(5.2), dtype=np.float32),
        "agents": {
            "boxes": np.zeros((0, 9, 5), np.float32),
            "valid": np.zeros((0, 9), bool),
            "type": [],
            "velocity": np.zeros((0, 2), np.float32),
        },
        "non_drivable": np.zeros((80, 64), dtype=bool),
    }
    row.update(overrides)
    return row


def collator(processor, **kwargs) -> ReadVLACollator:
    return ReadVLACollator(processor, NUM_RISK, NUM_QUERIES, **kwargs)


def ids_of(processor, tokens) -> list[int]:
    return processor.tokenizer.convert_tokens_to_ids(tokens)


def test_image_tokens_match_the_grid_and_images_fit_the_pixel_budget(processor):
    collate = collator(processor)
    batch = collate([scene(96, 64), scene(256, 128), scene(1024, 512)])
    # 96 x 64 (6144 px) is scaled up to 160 x 128 px to reach min_pixels = 16384; 256 x 128 is kept;
    # 1024 x 512 is scaled down to 704 x 352 px to stay under max_pixels = 262144.
    assert batch["image_grid_thw"].tolist() == [[1, 8, 10], [1, 8, 16], [1, 22, 44]]
    image_id = ids_of(processor, "<|image_pad|>")
    counts = (batch["input_ids"] == image_id).sum(dim=1)
    assert counts.tolist() == (batch["image_grid_thw"].prod(dim=1) // 4).tolist() == [20, 32, 242]
    assert batch["pixel_values"].shape == (80 + 128 + 968, 3 * 2 * 16 * 16)
    mm = batch["mm_token_type_ids"]
    assert torch.equal(mm == 1, batch["input_ids"] == image_id)


def test_placeholders_appear_once_in_order_after_the_image(processor):
    batch = collator(processor)([scene(), scene(instruction="Yield to the cyclist on the right.")])
    risk = ids_of(processor, [f"<|risk_{i}|>" for i in range(NUM_RISK)])
    traj = ids_of(processor, [f"<|traj_{i}|>" for i in range(NUM_QUERIES)])
    vision_end = ids_of(processor, "<|vision_end|>")
    pad = processor.tokenizer.pad_token_id
    for ids, mask in zip(batch["input_ids"].tolist(), batch["attention_mask"].tolist()):
        positions = [ids.index(t) for t in risk + traj]
        assert all(ids.count(t) == 1 for t in risk + traj)
        assert positions == sorted(positions) and positions == list(range(positions[0], positions[0] + 6))
        assert ids.index(vision_end) < positions[0]
        length = sum(mask)
        assert ids[length - 1] == traj[-1]  # the prompt ends at the last trajectory query
        assert all(t == pad for t in ids[length:]) and mask == [1] * length + [0] * (len(ids) - length)


def test_left_padding_puts_pads_first_and_aligns_the_last_query(processor):
    collate = collator(processor, padding_side="left")
    batch = collate([scene(), scene(instruction="A long instruction about a parked car blocking the lane.")])
    mask = batch["attention_mask"]
    assert mask[0, 0] == 0 and mask[1].all()
    num_pads = int((mask[0] == 0).sum())
    assert (batch["input_ids"][0, :num_pads] == processor.tokenizer.pad_token_id).all()
    assert mask[0, num_pads:].all()
    last_query = ids_of(processor, f"<|traj_{NUM_QUERIES - 1}|>")
    assert (batch["input_ids"][:, -1] == last_query).all()


def test_text_layout_of_the_prompt(processor):
    batch = collator(processor)([scene(instruction="Mind the bus.")])
    text = processor.tokenizer.decode(batch["input_ids"][0])
    assert "<|im_start|>system\nYou are a driving planner." in text
    assert "<|vision_end|>Command: turn left. Ego: 5.2 m/s, accel 0.3 m/s^2. Mind the bus.<|im_end|>" in text
    assert text.endswith(
        "<|im_start|>assistant\n<|risk_0|><|risk_1|><|risk_2|><|risk_3|><|traj_0|><|traj_1|>"
    )


def test_prompt_field_replaces_the_user_text_but_keeps_image_and_placeholders(processor):
    batch = collator(processor)([scene(prompt="Drive to the second exit of the roundabout.")])
    text = processor.tokenizer.decode(batch["input_ids"][0])
    assert "<|vision_end|>Drive to the second exit of the roundabout.<|im_end|>" in text
    assert "Command:" not in text
    assert text.count("<|image_pad|>") == 32 and text.endswith("<|traj_1|>")


def test_targets_round_trip(processor):
    boxes = np.zeros((2, 9, 5), dtype=np.float32)
    boxes[0, 0] = [60.5, -20.5, 0.0, 1.0, 1.0]  # t = 0: never part of the future occupancy
    for k in range(8):
        boxes[0, k + 1] = [10.5 + 2 * k, 0.5, 0.0, 3.0, 1.0]  # rows 9 + 2k .. 11 + 2k, column 32
    boxes[1, 1:] = [40.5, 10.5, 0.0, 1.0, 1.0]  # a second agent, observed only at slice 2
    valid = np.zeros((2, 9), dtype=bool)
    valid[0] = True
    valid[1, 3] = True
    agents = {"boxes": boxes, "valid": valid, "type": ["vehicle", "pedestrian"], "velocity": np.zeros((2, 2))}
    non_drivable = np.zeros((80, 64), dtype=bool)
    non_drivable[:, :10] = True
    row = scene(agents=agents, non_drivable=non_drivable, command="Right")
    batch = collator(processor)([row, scene()])
    torch.testing.assert_close(batch["trajectory"][0], torch.tensor(row["trajectory"]))
    assert batch["trajectory"].dtype == torch.float32 and batch["trajectory"].shape == (2, 8, 3)
    torch.testing.assert_close(batch["velocity"][0], torch.tensor([5.2, 0.1]))
    torch.testing.assert_close(batch["acceleration"][0], torch.tensor([0.3, 0.0]))
    assert batch["command_index"].tolist() == [2, 0]
    assert torch.equal(batch["non_drivable"][0], torch.from_numpy(non_drivable))
    occupancy = batch["agent_occupancy"]
    assert occupancy.shape == (2, 8, 80, 64) and occupancy.dtype == torch.bool
    for k in range(8):
        expected = torch.zeros(80, 64, dtype=torch.bool)
        expected[9 + 2 * k : 12 + 2 * k, 32] = True
        if k == 2:
            expected[40, 42] = True
        assert torch.equal(occupancy[0, k], expected), k
    assert not occupancy[1].any()
    # The residual scale is the model's (from its statistics), never a batch entry.
    assert set(batch) == {
        "input_ids", "attention_mask", "mm_token_type_ids", "pixel_values", "image_grid_thw",
        "velocity", "acceleration", "command_index", "trajectory", "non_drivable", "agent_occupancy",
    }  # fmt: skip


def test_inference_rows_are_plain_dicts(processor):
    collate = ReadVLACollator(processor, NUM_RISK, NUM_QUERIES, with_targets=False, padding_side="left")
    row = {
        "image": Image.new("RGB", (256, 128)),
        "command": "left",
        "ego_velocity": 5.2,  # a forward speed
        "ego_acceleration": [0.3, 0.0],
        "instruction": "Yield to the cyclist.",
    }
    batch, inputs = collate.collate([row])
    assert inputs == [RowInputs("turn left", (5.2, 0.0), (0.3, 0.0))]
    assert set(batch) == {
        "input_ids", "attention_mask", "mm_token_type_ids", "pixel_values", "image_grid_thw",
        "velocity", "acceleration", "command_index",
    }  # fmt: skip
    torch.testing.assert_close(batch["velocity"], torch.tensor([[5.2, 0.0]]))
    text = processor.tokenizer.decode(batch["input_ids"][0])
    assert "Command: turn left. Ego: 5.2 m/s, accel 0.3 m/s^2. Yield to the cyclist." in text


def test_refuses_a_tokenizer_without_placeholders_and_leaves_it_alone():
    bare = make_tiny_processor()
    size = len(bare.tokenizer)
    with pytest.raises(
        MissingPlaceholderTokensError, match=r"lacks the placeholder tokens <\|risk_0\|>"
    ) as info:
        ReadVLACollator(bare, NUM_RISK, NUM_QUERIES, with_targets=False)
    assert "read_vla.conventions.add_placeholder_tokens(processor.tokenizer, 4, 2)" in str(info.value)
    assert len(bare.tokenizer) == size


def test_bad_rows_and_settings_give_clear_errors(processor):
    collate = collator(processor)
    row = scene()
    del row["command"]
    with pytest.raises(ValueError, match="row 0 \\(token 'scene'\\): missing 'command'"):
        collate([row])
    with pytest.raises(ValueError, match="row 1 \\(token 'scene'\\): unknown command 'north'"):
        collate([scene(), scene(command="north")])
    with pytest.raises(ValueError, match="'instruction' contains a special token"):
        collate([scene(instruction="go <|traj_0|>")])
    with pytest.raises(ValueError, match=r"'trajectory' must be finite of shape \(8, 3\)"):
        collate([scene(trajectory=np.zeros((7, 3)))])
    with pytest.raises(ValueError, match="'ego_velocity' must be a finite number .* or two finite numbers"):
        collate([scene(ego_velocity=np.array([np.nan, 0.0]))])
    with pytest.raises(ValueError, match="padding_side must be 'left' or 'right'"):
        collator(processor, padding_side="middle")
    with pytest.raises(ValueError, match="min_pixels <= max_pixels"):
        collator(processor, min_pixels=10_000, max_pixels=5_000)


def test_none_pixel_budget_takes_the_processors_own(processor):
    collate = collator(processor, min_pixels=None, max_pixels=None)
    size = processor.image_processor.size
    assert (collate.min_pixels, collate.max_pixels) == (size["shortest_edge"], size["longest_edge"])


def test_batch_runs_through_the_tiny_qwen3_vl(processor):
    from transformers import Qwen3VLForConditionalGeneration

    from read_vla.testing import tiny_qwen3vl_config

    config = tiny_qwen3vl_config(processor.tokenizer)
    torch.manual_seed(0)
    model = Qwen3VLForConditionalGeneration(config).eval()
    model.resize_token_embeddings(len(processor.tokenizer))
    batch = collator(processor, padding_side="left")([scene(96, 64), scene(instruction="Stop.")])
    keys = ("input_ids", "attention_mask", "mm_token_type_ids", "pixel_values", "image_grid_thw")
    with torch.no_grad():
        out = model(**{k: batch[k] for k in keys})
    assert out.logits.shape[:2] == batch["input_ids"].shape and torch.isfinite(out.logits).all()


def test_rows_read_back_from_a_built_dataset(processor, tmp_path):
    from read_vla.data.builders import build_from_records
    from read_vla.data.io import load_scenes
    from tests.data.test_builders import write_records
    from tests.data.test_records import good_record

    (tmp_path / "images").mkdir()
    Image.new("RGB", (256, 128), (40, 40, 40)).save(tmp_path / "images" / "a.png")
    boxes = [[12.5 + t, 0.5, 0.0, 1.0, 1.0] for t in range(9)]
    records = [
        good_record(token="a", image="a.png", agents=[{"boxes": boxes, "type": "car"}]),
        good_record(token="b", image="a.png", drivable_area=[[[0, -5], [80, -5], [80, 5], [0, 5]]]),
    ]
    write_records(tmp_path / "r.jsonl", records)
    build_from_records(tmp_path / "r.jsonl", tmp_path / "images", tmp_path / "data", progress=False)
    train, _ = load_scenes(tmp_path / "data", "train")
    batch = ReadVLACollator(processor, NUM_RISK, NUM_QUERIES)([train[0], train[1]])
    assert batch["agent_occupancy"][0, 3, 16, 32] and batch["agent_occupancy"][0].sum() == 8
    assert batch["non_drivable"][1].sum() == 80 * 54 and not batch["non_drivable"][0].any()


def test_the_ego_state_has_one_spelling_the_schemas():
    from read_vla.data.schema import ARRAY_FIELDS

    assert {"ego_velocity", "ego_acceleration"} <= set(ARRAY_FIELDS)  # the keys rows are checked by
    for wrong, right in (("velocity", "ego_velocity"), ("acceleration", "ego_acceleration")):
        row = scene(**{wrong: [5.0, 0.0]})
        del row[right]
        with pytest.raises(ValueError) as info:
            row_inputs(row, "row 3 (token 'x')")
        assert str(info.value) == (
            f"row 3 (token 'x'): rows carry the ego state as {right!r} (the scene schema's key), not "
            f"{wrong!r}; rename {wrong!r} to {right!r}"
        )
    # Given both spellings, the row is refused too: 'velocity' would otherwise be silently ignored.
    with pytest.raises(ValueError, match="not 'velocity'"):
        row_inputs(scene(velocity=[9.0, 0.0]))
    row = scene()
    del row["ego_acceleration"]
    with pytest.raises(ValueError, match=r"^row: missing 'ego_acceleration'$"):
        row_inputs(row)


def test_row_inputs_are_what_the_batch_and_the_prompt_carry(processor):
    rows = [
        scene(command="Right", ego_velocity=[7.25, -0.5], ego_acceleration=-1.25),
        scene(command="straight"),
    ]
    batch, inputs = collator(processor).collate(rows)
    assert inputs[0] == RowInputs("turn right", (7.25, -0.5), (-1.25, 0.0))
    assert inputs[1].command == "go straight" and inputs[1].command_index == 1
    assert batch["command_index"].tolist() == [2, 1]
    torch.testing.assert_close(batch["velocity"], torch.tensor([[7.25, -0.5], [5.2, 0.1]]))
    torch.testing.assert_close(batch["acceleration"], torch.tensor([[-1.25, 0.0], [0.3, 0.0]]))
    text = processor.tokenizer.decode(batch["input_ids"][0])
    assert "Command: turn right. Ego: 7.2 m/s, accel -1.2 m/s^2." in text  # the checked, canonical inputs
    assert collator(processor).prompt_text(rows[0]).count("Command: turn right. Ego: 7.2 m/s") == 1
