"""NaVILA as a backbone: a VILA checkpoint (SigLIP-so400m/14-384 + ``mlp_downsample`` projector +
Llama-3-8B) on transformers' ``LlamaForCausalLM`` / ``SiglipVisionModel`` and our weight-for-weight
projector, with NaVILA's prompt and text actions.

Sources (read to build this; the code is ours): mateoguaman/NaVILA ``llava/model/llava_arch.py``
(checkpoint layout, ``encode_images`` = projector(vision_tower(images)), and
``prepare_inputs_labels_for_multimodal``: text embeddings with each image's tokens spliced in at
its ``<image>``, positions 0..n-1 over the real tokens), ``llava/model/multimodal_encoder/
vision_encoder.py`` (``hidden_states[mm_vision_select_layer]``, ``cls_patch`` = every token),
``llava/model/multimodal_projector/base_projector.py`` (``mlp_downsample``), ``llava/mm_utils.py``
(``tokenizer_image_token``, ``process_images``), ``llava/conversation.py`` (``llama_3``),
``llava/utils/tokenizer.py`` (the trained answer ends with ``<|end_of_text|>``), ``llava/eval/
run_navigation.py`` and ``evaluation/vlnce_baselines/navila_trainer.py`` (prompt, greedy decoding,
the action parser), ``scripts/train/sft_8frames.sh`` (the recipe); NVlabs/VILA
``llava/model/multimodal_projector/base_projector.py`` for the later row-major variant not used.

Context (Lc tokens): [intro; T x (history frame tokens, "\\n"); current frame tokens (V_t);
"\\n. Your assigned task is: \\""; instruction; the rest of the question + ``<|eot_id|>`` + the
assistant header; the head's tail (the teacher-forced answer)]. Each frame is 196 tokens (27 x 27
patches padded to 28 x 28, 2 x 2 merged). Position ids count real tokens only (``real_positions``:
VILA's 0..n-1 with padding removed); FINE's S + 1 tokens continue after them as 1-D positions. A
padded history frame (``history_mask`` False) is padding here (NaVILA feeds black frames instead).

Parameter groups: "lm" (the LM, or only its LoRA adapters, and the FINE-free head), "vision" (the
``tuned_vision_layers`` top SigLIP layers, ``train.lr_vision``), "projector" (``train.lr_projector``;
0 = lr_lm). NaVILA's recipe: everything at 1e-4, 1 epoch, bf16, vision tower tuned
(experiments/navila_8b/).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
from torch import nn

from finevln.backbones.base import Context, extend_positions, real_positions
from finevln.backbones.lm_adapter import LMAdapter
from finevln.backbones.text_actions import TextActionHead
from finevln.core.batch import NavBatch

if TYPE_CHECKING:
    from finevln.backbones.config import BackboneConfig

from finevln.backbones.navila.loading import load_llm, load_projector, vision_layers
from finevln.backbones.navila.processor import END_OF_TEXT, EOT, NavilaProcessor

__all__ = ["NavilaBackbone", "NavilaTextActionPolicy"]


class NavilaBackbone(LMAdapter):
    """Loading, the context, positions, groups (the LM run, batch checks, LoRA and the FINE readout:
    ``LMAdapter``; the head: ``NavilaTextActionPolicy``)."""

    uses_lm_head = True
    config_field = "backbone.navila"

    def setup_navila(self, cfg: "BackboneConfig", feature_dim: int, grid_hw: tuple[int, int]) -> None:
        n = cfg.navila
        self.cfg, self.ncfg = cfg, n
        self.processor_ = type(self).processor(cfg)
        configs = self.processor_.configs
        h = int(configs["llm"].hidden_size)
        if n.expect_hidden_size and h != n.expect_hidden_size:
            raise ValueError(f"{n.model_dir}: hidden size {h}, but backbone.navila.expect_hidden_size="
                             f"{n.expect_hidden_size} (a checkpoint of another size)")
        if h % cfg.fine_readout_heads:
            raise ValueError(f"backbone.fine_readout_heads={cfg.fine_readout_heads} must divide the model's hidden size {h}")
        width = int(configs["vision"].hidden_size)
        if feature_dim != width:
            raise ValueError(f"the frames' f_enc width is {feature_dim}, but {n.model_dir}'s vision tower is {width} "
                             "wide (the projector reads its features)")
        if grid_hw[0] != grid_hw[1]:
            raise ValueError(f"the patch grid {tuple(grid_hw)} is not square (mlp_downsample reads a square grid)")
        self.grid_hw = tuple(grid_hw)
        self._hidden = h
        self.attn_implementation = n.attn_implementation
        dtype = getattr(torch, n.dtype)
        llm = load_llm(n.model_dir, n.attn_implementation, n.dtype)
        self.lm, self.lm_head = llm.model, llm.lm_head
        depth = self.processor_.depth
        self.vision_layers = vision_layers(n.model_dir, depth, depth + n.tuned_vision_layers).to(dtype)
        self.projector = load_projector(n.model_dir, configs).to(dtype)
        self.tokens_per_frame = self.projector.tokens_per_frame(self.grid_hw)
        self.vocab_size = int(configs["llm"].vocab_size)
        self.segments = self.processor_.prompt_segments()
        self.history_frames = cfg.vlm.history_frames
        if n.gradient_checkpointing:
            self.lm.gradient_checkpointing_enable(gradient_checkpointing_kwargs={"use_reentrant": False})
        if n.lora_rank:
            self.inject_lora(n)
        self.fine_readout = None

    @classmethod
    def processor(cls, cfg: "BackboneConfig", **kwargs) -> NavilaProcessor:
        n = cfg.navila
        return NavilaProcessor(n.model_dir, cfg.vlm.max_instruction_tokens, tuned_vision_layers=n.tuned_vision_layers,
                               **kwargs)

    # --- context --------------------------------------------------------------------------------
    def visual_tokens(self, features: torch.Tensor) -> torch.Tensor:
        """(N, Np, Df) row-major f_enc -> (N, tokens_per_frame, H): the tuned SigLIP layers, then
        the projector (VILA's ``encode_images`` from the selected hidden state on)."""
        x = features.to(self.projector.layers[1].weight.dtype)
        for layer in self.vision_layers:
            x = layer(x, None)
        return self.projector(x).float()

    def encode_context(self, batch: NavBatch) -> Context:
        self.check_batch(batch)
        b = batch.batch_size
        device = batch.current_features.device
        n = self.tokens_per_frame
        emb_parts: list[torch.Tensor] = []
        valid_parts: list[torch.Tensor] = []

        def text(ids: list[int] | torch.Tensor, valid: torch.Tensor | None = None) -> None:
            t = torch.as_tensor(ids, dtype=torch.long, device=device)
            t = t.unsqueeze(0).expand(b, -1) if t.ndim == 1 else t
            emb_parts.append(self.embed(t))
            valid_parts.append(torch.ones_like(t, dtype=torch.bool) if valid is None else valid.bool())

        def image(tokens: torch.Tensor, valid: torch.Tensor) -> None:  # tokens (B, n, H), valid (B,)
            emb_parts.append(tokens)
            valid_parts.append(valid[:, None].expand(b, n))

        v_t = self.lay_out_prompt(batch, text, image)
        prompt_len = sum(p.shape[1] for p in emb_parts)
        tail_emb, tail_ids, tail_valid, blind = self.tail(batch)
        emb_parts.append(tail_emb)
        valid_parts.append(tail_valid)
        valid = torch.cat(valid_parts, 1)
        return self.make_context(torch.cat(emb_parts, 1), valid, real_positions(valid), v_t, batch, prompt_len,
                                 tail_ids.shape[1], blind)

    def extend_positions(self, position_ids: torch.Tensor, extra: int) -> torch.Tensor:
        return extend_positions(position_ids, extra)  # (B, L): Llama's 1-D rotary positions

    def parameter_groups(self) -> dict[str, list[nn.Parameter]]:
        """"vision": the tuned SigLIP layers; "projector": mm_projector; "lm": everything else
        that trains (the LM, or only its LoRA adapters, and the head)."""
        vision = [p for p in self.vision_layers.parameters() if p.requires_grad]
        projector = [p for p in self.projector.parameters() if p.requires_grad]
        ids = {id(p) for p in vision + projector}
        return {"lm": [p for p in self.parameters() if p.requires_grad and id(p) not in ids], "vision": vision,
                "projector": projector}

class NavilaTextActionPolicy(TextActionHead, NavilaBackbone):
    """NaVILA: the model writes "The next action is move forward 75 cm." after its navigation
    prompt; trained with cross-entropy on the answer tokens ending in ``<|end_of_text|>`` (VILA's
    llama_3 sep2), decoded greedily until ``<|end_of_text|>`` or ``<|eot_id|>`` (NaVILA's stop
    string), parsed and snapped to 25 / 50 / 75 cm and 15 / 30 / 45 degrees
    (``finevln.backbones.text_actions``, shared with ``qwen2_5_vl_text``)."""

    def __init__(self, cfg: "BackboneConfig", feature_dim: int, grid_hw: tuple[int, int]) -> None:
        nn.Module.__init__(self)
        self.setup_navila(cfg, feature_dim, grid_hw)
        n = cfg.navila
        self.setup_text_actions(n.max_answer_tokens, n.unparsable, [END_OF_TEXT, EOT], "backbone.navila")

