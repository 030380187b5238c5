"""Batches of driving questions for Qwen3-VL's own LM head: its chat template, answer-only labels.

A sample is ``{"image", "question", "answer"}`` (a driving-QA row's image with one of its
pairs, ``read_vla.data.qa_builder``). ``DrivingQACollator`` renders it with the processor's
chat template, the same way the real Qwen3-VL-2B and the tiny test base are prompted::

    <system> You answer questions about a driving scene ...
    <user> <image> Which way does the road ahead bend: left, straight or right?
    <assistant> left<|im_end|>

With answers (training) the sequence ends with the assistant's reply as the template closes
it, and ``labels`` supervise only the reply: the answer's tokens and the end-of-turn token
that closes it (so generation learns to stop); every other position is ``-100``. Without
answers (generation) the text ends at the generation prompt, left-padded, and ``model.generate``
writes the reply.

A conversation sample ``{"image", "questions", "answers"}`` (``QAConversations``: every question
of one scene) renders as consecutive user and assistant turns after the one image, and
``labels`` supervise every reply, each with its end-of-turn token.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch

from read_vla.data.collator import load_image, processor_batch, resize_to_budget

IGNORE_INDEX = -100  # label of a position the loss leaves out (torch's cross-entropy default)
QA_SYSTEM_PROMPT = "You answer questions about the driving scene in the front camera image, in a few words."


class DrivingQACollator:
    """Collate driving-QA samples into a Qwen3-VL batch.

    Args:
        processor: the base model's ``Qwen3VLProcessor`` (tokenizer with a chat template).
        min_pixels, max_pixels: image budget in pixels (qwen-vl-utils ``smart_resize``);
            ``None`` takes the processor's own setting.
        with_answers: append the answer and return ``labels`` (training, loss); otherwise end
            at the generation prompt (``model.generate``).
        padding_side: ``"right"`` or ``"left"``; ``None`` picks right with answers, left without.
        system_prompt: system turn text (``None`` leaves it out).

    Calling it on a list of samples returns the processor's ``input_ids``, ``attention_mask``,
    ``mm_token_type_ids`` (B, L), ``pixel_values``, ``image_grid_thw`` (B, 3), and with answers
    ``labels`` (B, L).
    """

    def __init__(
        self,
        processor,
        min_pixels: int | None = None,
        max_pixels: int | None = None,
        with_answers: bool = True,
        padding_side: str | None = None,
        system_prompt: str | None = QA_SYSTEM_PROMPT,
    ):
        self.processor = processor
        self.with_answers = with_answers
        self.padding_side = padding_side or ("right" if with_answers else "left")
        if self.padding_side not in ("left", "right"):
            raise ValueError(f"padding_side must be 'left' or 'right', got {padding_side!r}")
        self.system_prompt = system_prompt
        image_processor = processor.image_processor
        self.factor = int(image_processor.patch_size) * int(image_processor.merge_size)
        size = image_processor.size
        size = size if isinstance(size, Mapping) else vars(size)
        self.min_pixels = size.get("shortest_edge") if min_pixels is None else min_pixels
        self.max_pixels = size.get("longest_edge") if max_pixels is None else max_pixels
        if not (
            isinstance(self.min_pixels, int)
            and isinstance(self.max_pixels, int)
            and 0 < self.min_pixels <= self.max_pixels
        ):
            raise ValueError(
                f"need integers 0 < min_pixels <= max_pixels, got {self.min_pixels!r} and {self.max_pixels!r}"
            )

    # ------------------------------------------------------------------ pieces
    def resize(self, image):
        """``image`` resized so both sides are multiples of the patch factor within the pixel budget."""
        return resize_to_budget(image, self.factor, self.min_pixels, self.max_pixels)

    def messages(self, question: str, answer: str | None = None) -> list[dict]:
        """The chat messages of one sample (``processor.apply_chat_template`` format)."""
        messages = []
        if self.system_prompt:
            messages.append({"role": "system", "content": [{"type": "text", "text": self.system_prompt}]})
        messages.append({"role": "user", "content": [{"type": "image"}, {"type": "text", "text": question}]})
        if answer is not None:
            messages.append({"role": "assistant", "content": [{"type": "text", "text": answer}]})
        return messages

    def texts(self, question: str, answer: str | None = None) -> tuple[str, str]:
        """``(context, reply)``: the prompt up to the generation prompt, and the assistant's reply
        as the chat template closes it (``""`` without an answer), trailing whitespace dropped."""
        template = self.processor.apply_chat_template
        context = template(self.messages(question), tokenize=False, add_generation_prompt=True)
        if answer is None:
            return context, ""
        full = template(self.messages(question, answer), tokenize=False)
        if not full.startswith(context) or answer not in full[len(context) :]:
            raise ValueError(
                "the processor's chat template does not render an assistant turn as its generation prompt "
                "followed by the reply; use a Qwen3-VL processor whose template does"
            )
        return context, full[len(context) :].rstrip()

    def conversation_texts(self, questions: Sequence[str], answers: Sequence[str]) -> tuple[str, list[str]]:
        """``(text, replies)``: a conversation of the question and answer turns after one image, and each
        assistant reply as the chat template closes it (trailing whitespace dropped)."""
        template = self.processor.apply_chat_template
        messages = self.messages(questions[0])
        text, replies = "", []
        for turn, (question, answer) in enumerate(zip(questions, answers)):
            if turn:
                messages.append({"role": "user", "content": [{"type": "text", "text": question}]})
            context = template(messages, tokenize=False, add_generation_prompt=True)
            messages.append({"role": "assistant", "content": [{"type": "text", "text": answer}]})
            full = template(messages, tokenize=False)
            if (
                not context.startswith(text)
                or not full.startswith(context)
                or answer not in full[len(context) :]
            ):
                raise ValueError(
                    "the processor's chat template does not render a conversation as its turns in order; "
                    "use a Qwen3-VL processor whose template does"
                )
            replies.append(full[len(context) :].rstrip())
            text = context + replies[-1]
        return text, replies

    # ------------------------------------------------------------------ batch
    def _sample_texts(self, sample: Mapping, where: str) -> tuple[str, list[str]]:
        """``(text, replies)`` of one sample, single question or conversation, checked."""
        if "questions" in sample:
            questions, answers = sample.get("questions"), sample.get("answers") if self.with_answers else None
            if not isinstance(questions, Sequence) or isinstance(questions, str) or not questions:
                raise ValueError(f"{where}: 'questions' must be a non-empty list of strings")
            if not self.with_answers:
                raise ValueError(
                    f"{where}: a conversation ('questions') needs with_answers=True; ask one question at a time"
                )
            if (
                not isinstance(answers, Sequence)
                or isinstance(answers, str)
                or len(answers) != len(questions)
            ):
                raise ValueError(
                    f"{where}: 'answers' must be a list with one answer per question ({len(questions)})"
                )
            for question, answer in zip(questions, answers):
                if not isinstance(question, str) or not question.strip():
                    raise ValueError(f"{where}: every question must be a non-empty string")
                if not isinstance(answer, str) or not answer.strip():
                    raise ValueError(f"{where}: every answer must be a non-empty string")
            return self.conversation_texts(questions, answers)
        question = sample.get("question")
        if not isinstance(question, str) or not question.strip():
            raise ValueError(f"{where}: 'question' must be a non-empty string")
        answer = sample.get("answer") if self.with_answers else None
        if self.with_answers and (not isinstance(answer, str) or not answer.strip()):
            raise ValueError(f"{where}: 'answer' must be a non-empty string (with_answers=True)")
        context, reply = self.texts(question, answer)
        return context + reply, [reply] if reply else []

    def __call__(self, samples: Sequence[Mapping]) -> dict[str, torch.Tensor]:
        if isinstance(samples, Mapping) or not len(samples):
            raise ValueError("the collator takes a non-empty list of samples")
        texts, replies, images = [], [], []
        for index, sample in enumerate(samples):
            where = f"sample {index}" + (f" (token {sample['token']!r})" if sample.get("token") else "")
            if sample.get("image") is None:
                raise ValueError(f"{where}: missing 'image'")
            text, sample_replies = self._sample_texts(sample, where)
            texts.append(text)
            replies.append(sample_replies)
            images.append(self.resize(load_image(sample["image"], where)))
        batch = processor_batch(self.processor, texts, images, self.padding_side)
        if self.with_answers:
            batch["labels"] = self._labels(batch["input_ids"], replies)
        return batch

    def _labels(self, input_ids: torch.Tensor, replies: list[list[str]]) -> torch.Tensor:
        """``(B, L)`` labels: the tokens of each reply, right after its assistant header; ``IGNORE_INDEX`` elsewhere."""
        tokenizer = self.processor.tokenizer
        header = torch.tensor(tokenizer("<|im_start|>assistant\n", add_special_tokens=False)["input_ids"])
        labels = torch.full_like(input_ids, IGNORE_INDEX)
        for row, row_replies in enumerate(replies):
            ids = input_ids[row]
            windows = (
                ids.unfold(0, len(header), 1) if len(ids) >= len(header) else ids[:0].reshape(0, len(header))
            )
            starts = ((windows == header).all(dim=1)).nonzero().flatten() + len(header)
            if len(starts) != len(row_replies):
                raise ValueError(
                    f"sample {row}: found {len(starts)} assistant turns for {len(row_replies)} replies; "
                    "the labels cannot be placed"
                )
            for start, reply in zip(starts.tolist(), row_replies):
                span = slice(start, start + len(tokenizer(reply, add_special_tokens=False)["input_ids"]))
                if tokenizer.decode(ids[span]) != reply:
                    raise ValueError(
                        f"sample {row}: the reply {reply!r} does not tokenise the same alone as after its prompt; "
                        "the labels cannot be placed"
                    )
                labels[row, span] = ids[span]
        return labels
