"""The READ VLA planner (Sec. 3.3.2): Qwen3-VL + risk latents + trajectory queries.

The prompt's assistant turn holds ``Nr`` risk placeholders then ``M`` trajectory queries
(added special tokens, ``read_vla.conventions``). One forward pass of the backbone (a
prefill; nothing is generated) gives their hidden states ``H_r`` and ``H_a``; under causal
attention the queries see the image, the text and ``H_r``, while ``H_r`` never sees the
queries. ``H_r`` is decoded into the Gaussian risk field, ``H_a`` into ``M`` proposals and
their scores. Two options go beyond the paper's reading: ``decoder_image_view`` lets each
risk cell also read the language model's states at the image tokens through a learned view
of its own (``image_view.py``), and ``head_reads_cells`` lets the action head read the
decoder's coarse map beside ``H_a``. Training minimises

    L = L_traj + lambda_score * L_score + beta * L_field

with a winner-takes-all L1 trajectory loss on the proposal closest to the expert, a
cross-entropy teaching the scores which proposal that is, and the field constraints of
Sec. 3.2 (``read_vla.field.field_loss``), evaluated in float32.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import torch
from transformers import PreTrainedModel
from transformers.utils import ModelOutput

from read_vla.field import FieldTargets, GaussianRiskField, field_loss

from . import backbone as backbone_lib
from . import hub, saving
from .action_head import TrajectoryHead, planning_losses
from .configuration_read_vla import ConfigError, ReadVLAConfig
from .field_decoder import RiskFieldDecoder

LOSS_PARTS = ("trajectory", "score", "field", "ndr", "agent", "reg", "gt", "res", "dense")


@dataclass
class ReadVLAOutput(ModelOutput):
    """What ``ReadVLAForPlanning.forward`` returns (``B`` scenes, ``M`` proposals, ``K`` poses).

    Attributes:
        loss: scalar total loss (only when the batch holds a ``trajectory``).
        loss_dict: every part by name: ``trajectory``, ``score``, ``field`` (the weighted sum
            of the field terms, before ``beta``) and ``ndr``, ``agent``, ``reg``, ``gt``,
            ``res``, ``dense``; detached (the field terms are 0 when ``beta_field = 0``).
        proposals: ``(B, M, K, 3)`` poses ``(x, y, heading)`` in the ego frame.
        scores: ``(B, M)`` proposal logits.
        trajectory: ``(B, K, 3)`` the best-scored proposal.
        best_index: ``(B,)`` its index.
        field_weight, field_sigma_x, field_sigma_y: ``(B, T, H, W)`` float32 field parameters;
            None when ``beta_field = 0`` (the decoder is skipped). Plain tensors, for whatever
            moves or gathers outputs as tensors; ``field`` holds the same ones.
        risk_hidden_states: ``(B, Nr, d)`` ``H_r``.
        query_hidden_states: ``(B, M, d)`` ``H_a``.
        field: the decoded ``GaussianRiskField`` (batch ``B``), queryable anywhere; None when
            ``beta_field = 0``.
    """

    loss: torch.Tensor | None = None
    loss_dict: dict | None = None
    proposals: torch.Tensor | None = None
    scores: torch.Tensor | None = None
    trajectory: torch.Tensor | None = None
    best_index: torch.Tensor | None = None
    field_weight: torch.Tensor | None = None
    field_sigma_x: torch.Tensor | None = None
    field_sigma_y: torch.Tensor | None = None
    risk_hidden_states: torch.Tensor | None = None
    query_hidden_states: torch.Tensor | None = None
    field: GaussianRiskField | None = None


class ReadVLAForPlanning(PreTrainedModel):
    """Qwen3-VL with a risk-field decoder and a trajectory head, trained end to end.

    Build a new planner with ``from_base(base, config)``; load a trained one with
    ``from_pretrained(directory)``. The backbone is transformers' ``Qwen3VLForConditionalGeneration``
    (wrapped by peft in the ``lora`` and ``frozen`` modes); the heads hold float32 weights
    whatever the backbone's dtype, and ``processor`` is the Qwen3-VL processor whose
    tokenizer knows the placeholder tokens (saved with the checkpoint, never called here).
    """

    config_class = ReadVLAConfig
    base_model_prefix = "read_vla"
    main_input_name = "input_ids"
    supports_gradient_checkpointing = True

    def __init__(self, config: ReadVLAConfig, backbone=None) -> None:
        """The planner on ``backbone``; without one, on a random Qwen3-VL of ``config.backbone_config``
        (wrapped for the training mode), as ``AutoModel.from_config(config)`` builds it."""
        super().__init__(config)
        config.check()
        if config.risk_token_ids is None or config.backbone_hidden_size is None:
            raise ConfigError(
                "ReadVLAConfig has no placeholder token ids / backbone width; build the model with "
                "ReadVLAForPlanning.from_base(base, config) or load one with from_pretrained(directory)"
            )
        if backbone is None:
            backbone = backbone_lib.apply_training_mode(backbone_lib.build_qwen3_vl(config), config)
        d = config.backbone_hidden_size
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(config.init_seed)
            self.field_decoder = RiskFieldDecoder(
                d,
                config.grid,
                config.decoder_channels,
                tuple(config.risk_grid),
                config.sigma_min,
                config.sigma_max,
                config.decoder_initial_weight,
                config.decoder_standardize_tokens,
                config.decoder_cell_projection,
                config.decoder_image_view,
            )
            self.trajectory_head = TrajectoryHead(
                d,
                config.num_poses,
                config.pose_times,
                config.head_hidden_size,
                config.head_num_layers,
                config.head_uses_ego_state,
                config.predict_residual,
                config.head_standardize_states,
                config.num_queries,
                (config.decoder_channels[0], config.num_risk_tokens) if config.head_reads_cells else None,
            )
        if not config.uses_field:
            # beta_field = 0: the decoder never runs, so it gets no gradient and no optimiser state;
            # a head that reads its coarse map still trains the part that makes the map.
            self.field_decoder.requires_grad_(False)
            if config.head_reads_cells:
                for parameter in self.field_decoder.coarse_parameters():
                    parameter.requires_grad_(True)
        self.register_buffer("risk_token_ids", torch.tensor(config.risk_token_ids), persistent=False)
        self.register_buffer("traj_token_ids", torch.tensor(config.traj_token_ids), persistent=False)
        self.post_init()
        # Attached after post_init so transformers' weight initialisation never touches loaded weights.
        self.backbone = backbone
        self.processor = None
        self.statistics_extra: dict = {}

    def _init_weights(self, module) -> None:
        # The heads initialise themselves (seeded) in their constructors; nothing to redo here.
        return

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_base(
        cls,
        base_model_name_or_path=None,
        config: ReadVLAConfig | None = None,
        *,
        statistics: dict | None = None,
        trust_remote_code: bool = False,
    ) -> ReadVLAForPlanning:
        """A new planner on a pretrained Qwen3-VL (hub id or local directory).

        Loads the base model and its processor, adds the ``<|risk_i|>`` / ``<|traj_i|>``
        special tokens (growing the embedding table when it has no spare rows), initialises
        their rows, wraps the backbone for the configured training mode and builds the heads.

        Args:
            base_model_name_or_path: the base; defaults to ``config.base_model_name_or_path``.
            config: planner settings; defaults to ``ReadVLAConfig()``.
            statistics: dataset statistics (``read_vla.statistics``); identity if omitted.
            trust_remote_code: passed to transformers (Qwen3-VL itself never needs it).

        Returns:
            The planner in training mode, with ``processor`` set.
        """
        from transformers import AutoProcessor

        config = ReadVLAConfig(**config.to_diff_dict()) if config is not None else ReadVLAConfig()
        if base_model_name_or_path is not None:
            config.base_model_name_or_path = str(base_model_name_or_path)
        base = config.base_model_name_or_path
        model = backbone_lib.load_qwen3_vl(base, config, trust_remote_code=trust_remote_code)
        processor = AutoProcessor.from_pretrained(base, trust_remote_code=trust_remote_code)
        return cls.from_backbone(model, processor, config, statistics=statistics)

    @classmethod
    def from_backbone(
        cls, backbone, processor, config: ReadVLAConfig, *, statistics: dict | None = None
    ) -> ReadVLAForPlanning:
        """A new planner on an already loaded ``Qwen3VLForConditionalGeneration``.

        ``from_base`` without the loading: adds the placeholder tokens to ``processor``'s
        tokenizer and rows to ``backbone`` (in place), then wraps it for the training mode.
        ``config.base_model_name_or_path`` should say where the backbone's weights live, so
        adapter checkpoints can find them again.
        """
        config = ReadVLAConfig(**config.to_diff_dict())
        risk_ids, traj_ids = backbone_lib.add_placeholder_rows(
            backbone, processor.tokenizer, config.num_risk_tokens, config.num_queries, config.init_seed
        )
        config.risk_token_ids = list(risk_ids)
        config.traj_token_ids = list(traj_ids)
        config.backbone_hidden_size = backbone.config.text_config.hidden_size
        config.backbone_vocab_size = backbone.get_input_embeddings().weight.shape[0]
        # As config.json holds it (JSON keys are strings), so a saved config equals the live one.
        config.backbone_config = json.loads(json.dumps(backbone.config.to_diff_dict()))
        config.check()
        wrapped = backbone_lib.apply_training_mode(backbone, config)
        planner = cls(config, wrapped)
        planner.processor = processor
        if statistics is not None:
            planner.set_statistics(statistics)
        return planner.train()

    @classmethod
    def from_pretrained(
        cls,
        pretrained_model_name_or_path,
        *,
        base_model_name_or_path=None,
        is_trainable: bool = False,
        trust_remote_code: bool = False,
        revision: str | None = None,
        token: str | bool | None = None,
        cache_dir=None,
        local_files_only: bool = False,
        force_download: bool = False,
        **kwargs,
    ) -> ReadVLAForPlanning:
        """Load a planner saved by ``save_pretrained`` or ``save_merged``: a local folder or a Hub repo.

        Args:
            pretrained_model_name_or_path: the checkpoint folder, or a Hub model repo id
                (``owner/name``) holding one, fetched with ``huggingface_hub.snapshot_download``.
            base_model_name_or_path: where the base model lives, overriding the path recorded
                in the config (adapter checkpoints only; e.g. a local copy of the hub model).
            is_trainable: keep the training mode's trainable weights trainable (resume);
                otherwise every weight is frozen and the model is in eval mode. A merged
                export loaded this way in ``lora`` mode gets fresh adapters on the merged weights.
            trust_remote_code: passed to transformers; never needed for Qwen3-VL.
            revision, token, cache_dir, local_files_only, force_download: as for
                ``huggingface_hub.snapshot_download``, for a repo id.
            kwargs: what ``AutoModel.from_pretrained`` passes along (``config``, ignored: the
                checkpoint's own is used; ``subfolder``); anything else is an error.
        """
        # What AutoModel.from_pretrained passes along: its config (the checkpoint's own is used)
        # and hub settings that are empty unless a user set them.
        kwargs.pop("config", None)
        kwargs.pop("_from_auto", None)
        kwargs.pop("_commit_hash", None)
        subfolder = kwargs.pop("subfolder", "") or ""
        if not kwargs.get("proxies"):
            kwargs.pop("proxies", None)
        adapter = kwargs.pop("adapter_kwargs", None) or {}
        if any(value is not None for key, value in adapter.items() if key not in ("revision", "token")):
            raise TypeError(
                f"ReadVLAForPlanning.from_pretrained: adapter_kwargs {sorted(adapter)} are not supported"
            )
        if kwargs:
            raise TypeError(
                f"ReadVLAForPlanning.from_pretrained got unexpected arguments {sorted(kwargs)}; it takes "
                "base_model_name_or_path, is_trainable, trust_remote_code, revision, token, cache_dir, "
                "local_files_only and force_download"
            )
        directory = hub.resolve_checkpoint(
            pretrained_model_name_or_path,
            revision=revision,
            token=token,
            cache_dir=cache_dir,
            local_files_only=local_files_only,
            force_download=force_download,
        )
        if subfolder:
            directory = directory / subfolder
        return saving.load(
            cls,
            directory,
            base_model_name_or_path=base_model_name_or_path,
            is_trainable=is_trainable,
            trust_remote_code=trust_remote_code,
        )

    def save_pretrained(
        self,
        save_directory,
        *,
        overwrite: bool = False,
        model_card: hub.ModelCardInfo | None = None,
        push_to_hub: bool = False,
        is_main_process: bool = True,
        safe_serialization: bool = True,
        **push_kwargs,
    ) -> None:
        """Write config, heads, statistics, processor, the adapter (or full backbone) and a model card.

        Safetensors and JSON only. The directory is written to a temporary sibling and
        renamed into place; an existing directory is an error unless ``overwrite``.
        ``model_card``: the training preset, dataset and evaluation results the card
        (``README.md``) reports; by default those of the training run folder around
        ``save_directory``, if any (``read_vla.model.hub``).

        As in transformers: ``is_main_process=False`` writes nothing (call it on every process
        of a distributed run), and ``push_to_hub=True`` uploads the folder afterwards to
        ``repo_id`` (default: the folder's name), with ``push_to_hub``'s keywords
        (``commit_message``, ``private``, ``token``, ``revision``, ``create_pr``).
        """
        if safe_serialization is False:
            raise ValueError("read_vla checkpoints are safetensors only; drop safe_serialization=False")
        allowed = {"repo_id", "commit_message", "private", "token", "revision", "create_pr"}
        unknown = sorted(set(push_kwargs) - (allowed if push_to_hub else set()))
        if unknown:
            hint = "" if push_to_hub else " (the Hub keywords need push_to_hub=True)"
            raise TypeError(f"save_pretrained got unexpected arguments {unknown}{hint}")
        repo_id = push_kwargs.pop("repo_id", None)
        if push_to_hub and not repo_id:
            raise ValueError(
                "save_pretrained(push_to_hub=True) needs repo_id='owner/name', the model repo to upload to"
            )
        if not is_main_process:
            return
        card = hub.card_for(self, save_directory, model_card)
        saving.save(self, save_directory, overwrite=overwrite, merged=False, card=card)
        if push_to_hub:
            hub.upload_folder(save_directory, repo_id, **push_kwargs)

    def push_to_hub(self, repo_id: str, **kwargs):
        """Upload the folder ``save_pretrained`` writes to the Hub model repo ``repo_id``.

        Keywords as ``read_vla.model.hub.push_to_hub`` (commit_message, private, token,
        revision, create_pr, model_card, mirror). Returns the upload's ``CommitInfo``.
        """
        return hub.push_to_hub(self, repo_id, **kwargs)

    def save_merged(
        self, save_directory, *, overwrite: bool = False, model_card: hub.ModelCardInfo | None = None
    ) -> None:
        """Export a standalone checkpoint: LoRA and token rows merged into a full Qwen3-VL.

        The ``backbone/`` folder it writes is an ordinary Qwen3-VL checkpoint
        (``Qwen3VLForConditionalGeneration.from_pretrained`` loads it); the planner loads
        without the base model. Merging works on a copy, so this model keeps its adapters
        (and needs memory for a second backbone while exporting).
        """
        card = hub.card_for(self, save_directory, model_card, merged=True)
        saving.save(self, save_directory, overwrite=overwrite, merged=True, card=card)

    # ------------------------------------------------------------------ statistics
    def set_statistics(self, statistics: dict, source: str = "statistics") -> None:
        """Use dataset ``statistics`` (a dict, or an object with ``to_dict()``) to normalise targets.

        See ``read_vla.statistics`` for the keys; other keys are kept and saved with them.
        """
        if not isinstance(statistics, dict) and hasattr(statistics, "to_dict"):
            statistics = statistics.to_dict()
        self.trajectory_head.set_statistics(statistics, source)
        self.statistics_extra = {
            k: v for k, v in statistics.items() if k not in self.trajectory_head.statistics()
        }

    @property
    def statistics(self) -> dict[str, torch.Tensor]:
        """The dataset statistics in use, as float32 tensors."""
        return self.trajectory_head.statistics()

    # ------------------------------------------------------------------ helpers
    @property
    def vision_language_model(self):
        """The inner ``Qwen3VLModel`` the forward pass runs (adapters injected)."""
        return backbone_lib.vision_language_model(self.backbone)

    def risk_field(self, output: ReadVLAOutput) -> GaussianRiskField:
        """The queryable ``GaussianRiskField`` of a forward output (``output.field``)."""
        if output.field is None:
            raise ValueError(
                "this planner was trained with beta_field = 0 and decodes no risk field; "
                "refine on the rule-based field instead (read_vla.field.rule_based_field)"
            )
        return output.field

    def trainable_parameter_counts(self) -> dict[str, int]:
        """Trainable parameters by part: ``lora``, ``token_rows``, ``backbone`` (other weights), heads."""
        counts = {"lora": 0, "token_rows": 0, "backbone": 0, "field_decoder": 0, "trajectory_head": 0}
        for name, parameter in self.named_parameters():
            if not parameter.requires_grad:
                continue
            if name.startswith("field_decoder."):
                part = "field_decoder"
            elif name.startswith("trajectory_head."):
                part = "trajectory_head"
            elif "lora_" in name:
                part = "lora"
            elif "trainable_tokens" in name:
                part = "token_rows"
            else:
                part = "backbone"
            counts[part] += parameter.numel()
        counts["total"] = sum(counts.values())
        return counts

    def _backward_compatibility_gradient_checkpointing(self) -> None:
        # transformers would read config.gradient_checkpointing at construction and then delete
        # it from the config; here the field is applied to the backbone (and kept) instead.
        return

    def activation_checkpointing_enable(self, activation_checkpointing_kwargs=None, **kwargs) -> None:
        """Recompute the backbone's activations in backward (the heads are small)."""
        kwargs.setdefault(
            "activation_checkpointing_kwargs", activation_checkpointing_kwargs or {"use_reentrant": False}
        )
        backbone_lib.enable_activation_checkpointing(backbone_lib.unwrap(self.backbone), **kwargs)

    def gradient_checkpointing_enable(self, gradient_checkpointing_kwargs=None, **kwargs) -> None:
        self.activation_checkpointing_enable(gradient_checkpointing_kwargs, **kwargs)

    def gradient_checkpointing_disable(self) -> None:
        backbone_lib.disable_activation_checkpointing(backbone_lib.unwrap(self.backbone))

    def _placeholder_states(
        self, hidden: torch.Tensor, input_ids: torch.Tensor, ids: torch.Tensor, kind: str
    ):
        """Gather ``(B, n, d)`` hidden states at the placeholder tokens ``ids`` (found by token id)."""
        B = input_ids.shape[0]
        n = ids.numel()
        mask = torch.isin(input_ids, ids)  # (B, L)
        counts = mask.sum(dim=1)
        if (counts != n).any():
            row = int((counts != n).nonzero()[0])
            raise ValueError(
                f"input_ids row {row} holds {int(counts[row])} {kind} placeholder tokens, expected {n}; "
                "build prompts with read_vla.data.prompt and the checkpoint's processor"
            )
        found = input_ids[mask].view(B, n)
        if not torch.equal(found, ids.expand(B, n)):
            raise ValueError(
                f"the {kind} placeholder tokens of input_ids are out of order; expected ids {ids.tolist()}"
            )
        return hidden[mask].view(B, n, hidden.shape[-1])

    def _image_maps(
        self, hidden: torch.Tensor, input_ids: torch.Tensor, image_grid_thw: torch.Tensor | None
    ) -> list[torch.Tensor]:
        """Each row's last hidden states at its image tokens, on the image's token grid: ``(d, h, w)``.

        Qwen3-VL emits one token per ``merge x merge`` block of patches, row by row, so a row's
        ``h * w`` image tokens reshape to its grid (``image_grid_thw`` over the merge size).
        """
        vlm_config = self.vision_language_model.config
        if image_grid_thw is None:
            raise ValueError("decoder_image_view needs the batch's images (pixel_values, image_grid_thw)")
        merge = vlm_config.vision_config.spatial_merge_size
        is_image = input_ids == vlm_config.image_token_id  # (B, L)
        B = input_ids.shape[0]
        if image_grid_thw.shape[0] != B:
            raise ValueError(
                f"decoder_image_view reads one image per row; the batch has {image_grid_thw.shape[0]} "
                f"images for {B} rows"
            )
        maps = []
        for row in range(B):
            t, gh, gw = (int(v) for v in image_grid_thw[row])
            h, w = gh // merge, gw // merge
            states = hidden[row][is_image[row]]  # (t * h * w, d)
            if states.shape[0] != t * h * w:
                raise ValueError(
                    f"input_ids row {row} holds {states.shape[0]} image tokens, its image_grid_thw "
                    f"({t}, {gh}, {gw}) gives {t * h * w}"
                )
            maps.append(states.view(t, h, w, -1)[0].permute(2, 0, 1))  # the first (only) frame
        return maps

    # ------------------------------------------------------------------ forward
    def forward(
        self,
        input_ids: torch.Tensor,
        attention_mask: torch.Tensor | None = None,
        mm_token_type_ids: torch.Tensor | None = None,
        pixel_values: torch.Tensor | None = None,
        image_grid_thw: torch.Tensor | None = None,
        velocity: torch.Tensor | None = None,
        acceleration: torch.Tensor | None = None,
        command_index: torch.Tensor | None = None,
        trajectory: torch.Tensor | None = None,
        non_drivable: torch.Tensor | None = None,
        agent_occupancy: torch.Tensor | None = None,
        rule_based_target: torch.Tensor | None = None,
    ) -> ReadVLAOutput:
        """One prefill of the backbone, then the field decoder and the action head.

        Args:
            input_ids, attention_mask, mm_token_type_ids, pixel_values, image_grid_thw: the
                processor's tensors (``(B, L)`` and the image patches), as the collator returns them.
            velocity: ``(B, 2)`` ego velocity, m/s.
            acceleration: ``(B, 2)`` ego acceleration, m/s^2.
            command_index: ``(B,)`` long, NAVSIM order (left, straight, right, unknown).
            trajectory: ``(B, K, 3)`` expert poses; when given, the loss is computed.
            non_drivable: ``(B, H, W)`` bool, optional target of ``L_ndr``.
            agent_occupancy: ``(B, T, H, W)`` bool, optional target of ``L_agent``.
            rule_based_target: ``(B, T, H, W)`` rule-based grid values, the target of the
                dense control term (``field_weight_dense > 0``).

        Returns:
            ``ReadVLAOutput``.
        """
        outputs = self.vision_language_model(
            input_ids=input_ids,
            attention_mask=attention_mask,
            mm_token_type_ids=mm_token_type_ids,
            pixel_values=pixel_values,
            image_grid_thw=image_grid_thw,
            use_cache=False,
        )
        hidden = outputs.last_hidden_state  # (B, L, d)
        risk_states = self._placeholder_states(hidden, input_ids, self.risk_token_ids, "risk")  # (B, Nr, d)
        query_states = self._placeholder_states(
            hidden, input_ids, self.traj_token_ids, "trajectory"
        )  # (B, M, d)

        # float32 parameters (B, T, H, W); beta_field = 0 skips the decoder and its losses.
        field, coarse = None, None
        if self.config.uses_field or self.config.head_reads_cells:
            inputs = [risk_states]
            if self.config.decoder_image_view:
                inputs.append(self._image_maps(hidden, input_ids, image_grid_thw))
            if not self.config.head_reads_cells:
                field = self.field_decoder(*inputs)
            elif self.config.uses_field:
                field, coarse = self.field_decoder(*inputs, parts="both")  # coarse: (B, C0, h, w)
            else:
                coarse = self.field_decoder(*inputs, parts="coarse_map")
        proposals, scores = self.trajectory_head(
            query_states,
            velocity,
            acceleration,
            command_index,
            coarse if self.config.head_reads_cells else None,
        )
        best = scores.argmax(dim=-1)  # (B,)
        chosen = proposals[torch.arange(proposals.shape[0], device=proposals.device), best]  # (B, K, 3)

        loss, loss_dict = None, None
        if trajectory is not None:
            loss, loss_dict = self._loss(
                field,
                proposals,
                scores,
                trajectory,
                velocity,
                non_drivable,
                agent_occupancy,
                rule_based_target,
            )
        return ReadVLAOutput(
            loss=loss,
            loss_dict=loss_dict,
            proposals=proposals,
            scores=scores,
            trajectory=chosen,
            best_index=best,
            field_weight=None if field is None else field.weight,
            field_sigma_x=None if field is None else field.sigma_x,
            field_sigma_y=None if field is None else field.sigma_y,
            risk_hidden_states=risk_states,
            query_hidden_states=query_states,
            field=field,
        )

    def _loss(
        self,
        field,
        proposals,
        scores,
        trajectory,
        velocity,
        non_drivable,
        agent_occupancy,
        rule_based_target,
    ):
        config = self.config
        trajectory = trajectory.float()
        trajectory_loss, score_loss, _ = planning_losses(
            proposals, scores, trajectory, self.trajectory_head.error_scale()
        )
        loss = trajectory_loss + config.lambda_score * score_loss
        if field is None:  # beta_field = 0: no decoder, no field terms
            zero = torch.zeros((), device=trajectory.device)
            loss_dict = {"trajectory": trajectory_loss, "score": score_loss}
            loss_dict.update({name: zero for name in LOSS_PARTS[2:]})
            return loss, {name: loss_dict[name].detach() for name in LOSS_PARTS}
        if velocity is None:
            raise ValueError("the loss needs velocity (B, 2) for the kinematic-residual constraint")
        if config.field_weight_dense > 0 and rule_based_target is None:
            raise ValueError(
                "field_weight_dense > 0 needs the batch's rule_based_target (B, T, H, W); "
                "build the collator with rule_based_target=True"
            )
        # Field math in float32 whatever autocast says (dtype convention: read_vla/model/precision.py).
        with torch.autocast(device_type=proposals.device.type, enabled=False):
            targets = FieldTargets(
                trajectory=trajectory,
                velocity=velocity.float(),
                # s_t of Eq. (7): the model's own buffer, from the statistics it was built with.
                residual_scale=self.trajectory_head.residual_scale.float(),
                non_drivable=non_drivable,
                agent_occupancy=agent_occupancy,
                dense_target=rule_based_target,
            )
            field_total, parts = field_loss(field, targets, config.field_loss_weights)
        loss = loss + config.beta_field * field_total
        loss_dict = {"trajectory": trajectory_loss, "score": score_loss, "field": field_total, **parts}
        return loss, {name: loss_dict[name].detach() for name in LOSS_PARTS}
