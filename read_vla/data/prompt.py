"""The chat prompt of every READ VLA sample (the layout below; ``read_vla/conventions.py`` for the tokens).

One function builds the messages for training rows and for the planner alike, so the
model sees exactly the same text at inference as in training::

    <system> You are a driving planner ...
    <user> <image> Command: turn left. Ego: 5.2 m/s, accel 0.3 m/s^2. [instruction]
    <assistant> <|risk_0|> ... <|risk_{Nr-1}|> <|traj_0|> ... <|traj_{M-1}|>

The assistant turn holds only the placeholder tokens and is not closed: the sequence ends
at the last trajectory query, whose hidden state is read after one forward pass.

These functions format; they do not check. The command and the ego state reach them checked
and canonical from ``read_vla.data.collator.row_inputs``, where every row enters.
"""

from __future__ import annotations

from read_vla.conventions import placeholder_tokens

DEFAULT_SYSTEM_PROMPT = (
    "You are a driving planner. From the front camera image, the navigation command and the ego "
    "state, assess the risk around the ego vehicle and plan its trajectory for the next 4 seconds."
)


def _fixed(value: float) -> str:
    # One decimal, and never "-0.0": a sign on zero would make equal states read differently.
    text = f"{value:.1f}"
    return "0.0" if text == "-0.0" else text


def format_ego_state(velocity, acceleration) -> str:
    """The ego-state sentence, e.g. ``"Ego: 5.2 m/s, accel 0.3 m/s^2."``.

    Args:
        velocity: ``(vx, vy)`` in m/s (ego frame).
        acceleration: ``(ax, ay)`` in m/s^2.

    Returns:
        The sentence with the longitudinal components ``vx`` and ``ax`` (signed: braking reads
        as a negative acceleration). The lateral parts reach the model as numbers, not text.
    """
    return f"Ego: {_fixed(float(velocity[0]))} m/s, accel {_fixed(float(acceleration[0]))} m/s^2."


def format_user_text(command: str, velocity, acceleration, instruction: str | None = None) -> str:
    """The text of the user turn: command, ego state, then the optional free-text instruction.

    Args:
        command: a canonical navigation command (``read_vla.conventions.COMMANDS``).
        velocity: ``(vx, vy)`` m/s.
        acceleration: ``(ax, ay)`` m/s^2.
        instruction: extra free text appended after the ego state; empty or ``None`` for none.

    Returns:
        e.g. ``"Command: turn left. Ego: 5.2 m/s, accel 0.3 m/s^2. Yield to the cyclist."``.
    """
    text = f"Command: {command}. {format_ego_state(velocity, acceleration)}"
    if instruction is not None and not isinstance(instruction, str):
        raise ValueError(f"instruction must be a string, got {type(instruction).__name__}")
    if instruction and instruction.strip():
        text = f"{text} {instruction.strip()}"
    return text


def build_messages(
    command: str,
    velocity,
    acceleration,
    num_risk_tokens: int,
    num_queries: int,
    instruction: str | None = None,
    prompt: str | None = None,
    system_prompt: str | None = DEFAULT_SYSTEM_PROMPT,
) -> list[dict]:
    """Chat messages of one sample, in the format of ``processor.apply_chat_template``.

    Args:
        command, velocity, acceleration, instruction: as in ``format_user_text``.
        num_risk_tokens: number of risk-latent placeholders ``Nr``.
        num_queries: number of trajectory-query placeholders ``M``.
        prompt: when non-empty, replaces the whole user text (command, ego state and
            instruction); the image and the placeholders are still placed.
        system_prompt: system turn text; ``None`` or empty leaves the system turn out.

    Returns:
        ``[system?, user, assistant]``: the user turn is ``[image, text]``; the assistant turn is
        the ``Nr`` risk tokens followed by the ``M`` trajectory queries.
    """
    if not isinstance(num_risk_tokens, int) or num_risk_tokens < 1:
        raise ValueError(f"num_risk_tokens must be a positive integer, got {num_risk_tokens!r}")
    if not isinstance(num_queries, int) or num_queries < 1:
        raise ValueError(f"num_queries must be a positive integer, got {num_queries!r}")
    if prompt is not None and not isinstance(prompt, str):
        raise ValueError(f"prompt must be a string, got {type(prompt).__name__}")
    if prompt and prompt.strip():
        user_text = prompt.strip()
    else:
        user_text = format_user_text(command, velocity, acceleration, instruction)
    messages = []
    if system_prompt:
        messages.append({"role": "system", "content": [{"type": "text", "text": system_prompt}]})
    messages.append({"role": "user", "content": [{"type": "image"}, {"type": "text", "text": user_text}]})
    messages.append(
        {
            "role": "assistant",
            "content": [{"type": "text", "text": "".join(placeholder_tokens(num_risk_tokens, num_queries))}],
        }
    )
    return messages


def render_prompt(processor, messages: list[dict]) -> str:
    """Render ``messages`` with the processor's chat template, ending at the last placeholder.

    The context (system and user turns) is rendered with the generation prompt, and the
    assistant's placeholders are appended verbatim: the assistant turn stays open, so no
    end-of-turn token follows the trajectory queries.

    Args:
        processor: anything with ``apply_chat_template`` (a processor or a tokenizer).
        messages: from ``build_messages``; the last message must be the assistant turn.

    Returns:
        The prompt text, with one ``<|vision_start|><|image_pad|><|vision_end|>`` per image
        for the processor to expand.
    """
    if not messages or messages[-1]["role"] != "assistant":
        raise ValueError("render_prompt needs messages ending with the assistant turn (see build_messages)")
    context = processor.apply_chat_template(messages[:-1], tokenize=False, add_generation_prompt=True)
    content = messages[-1]["content"]
    answer = content if isinstance(content, str) else "".join(item["text"] for item in content)
    return context + answer
