"""The small causal VLM shared by both embedded policies.

Context layout (Lc tokens): [instruction tokens (Li); history frames (Th x P, each frame's
patch grid average-pooled to P tokens); current frame patch tokens V_t (Np); head queries (Q)];
with ``backbone.vlm.context_order=frames_first`` the instruction moves after the current frame.
The head queries are learned tokens at the end of the context: one "action query" for the
discrete policy, the latent query tokens of InternVLA-N1 for the continuous one. Their hidden
states are h_t. FINE's tokens, when attached, are appended after the queries, so the
context's own reading (queries included) is unchanged by them (the mask keeps context rows
blind to FINE tokens) and the head receives them through its FINE readout.
"""

from __future__ import annotations

import functools
from typing import TYPE_CHECKING
import math

import torch
from torch import nn

from finevln.backbones.base import Context, causal_context_mask, extend_positions, real_positions
from finevln.backbones.config import VLMConfig
from finevln.core.batch import NavBatch

if TYPE_CHECKING:
    from finevln.backbones.config import BackboneConfig

TOKEN_TYPES = {"instruction": 0, "history": 1, "current": 2, "query": 3}


@functools.lru_cache(maxsize=1)
def _minilm_word_embeddings() -> torch.Tensor:
    from finevln.encoders.text import load_word_embeddings

    return load_word_embeddings()


class FrozenInstructionEncoder:
    """The frozen MiniLM encoder over the instruction tokens (``text_embedding:
    minilm_contextual``): its last hidden states ``(B, Li, 384)`` under the instruction mask.

    Not an ``nn.Module`` attribute of the policy on purpose: its weights come from the installed
    MiniLM, not the checkpoint, and it takes no part in the optimiser, DDP or ``state_dict``.
    Each distinct instruction is encoded once per process (an instruction repeats on every
    frame of its episode)."""

    def __init__(self) -> None:
        from finevln.encoders.text import MiniLMTextEncoder

        self.model = MiniLMTextEncoder().model  # the installed MiniLM, loaded offline, eval, frozen
        self.dim = int(self.model.config.hidden_size)
        self._cache: dict[bytes, torch.Tensor] = {}

    @torch.no_grad()
    def __call__(self, ids: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        b, li = ids.shape
        out = torch.zeros(b, li, self.dim, device=ids.device)
        lengths_t = mask.long().sum(1)
        if not torch.equal(mask.bool(), torch.arange(li, device=mask.device)[None] < lengths_t[:, None]):
            raise ValueError("batch.instruction_mask must mark a prefix of real tokens (right padding) for "
                             "backbone.vlm.text_embedding=minilm_contextual")
        lengths = lengths_t.tolist()
        keys = [ids[i, : lengths[i]].cpu().numpy().tobytes() for i in range(b)]
        missing = [k for k in dict.fromkeys(keys) if k not in self._cache]
        if missing:
            first = [keys.index(k) for k in missing]
            sub_ids, sub_mask = ids[first].cpu(), mask[first].cpu().long()
            hidden = self.model(input_ids=sub_ids, attention_mask=sub_mask).last_hidden_state.float()
            for j, k in enumerate(missing):
                self._cache[k] = hidden[j, : lengths[first[j]]].clone()
        for i, k in enumerate(keys):
            out[i, : lengths[i]] = self._cache[k].to(ids.device)
        return out


@functools.lru_cache(maxsize=1)
def _instruction_encoder() -> FrozenInstructionEncoder:
    return FrozenInstructionEncoder()


class MiniLMLanguageModel(nn.Module):
    """``backbone.vlm.lm: minilm``: the first ``num_layers`` layers of the pretrained
    all-MiniLM-L6-v2 encoder (a BERT; the wheel's own weights, loaded offline) as the VLM's
    language model, so that the LM starts out reading words as the paper's pretrained VLM does.

    It runs over ``inputs_embeds`` like the decoders: its absolute position embeddings, the
    token-type-0 embedding and the embedding LayerNorm are added as in ``BertEmbeddings``, then
    the layers under the VLM's own additive 4-D mask (causal context + FINE isolation), so the
    mask semantics are those of the other LMs. Dropout is 0, as for the decoders."""

    def __init__(self, cfg: VLMConfig) -> None:
        super().__init__()
        from transformers import BertModel

        from finevln.encoders.text import default_model_path

        bert = BertModel.from_pretrained(str(default_model_path()), local_files_only=True,
                                         attn_implementation=cfg.attn_implementation,
                                         hidden_dropout_prob=0.0, attention_probs_dropout_prob=0.0)
        c = bert.config
        if (c.hidden_size, c.num_attention_heads) != (cfg.hidden_size, cfg.num_heads) or c.num_hidden_layers < cfg.num_layers:
            raise ValueError(f"{default_model_path()}: MiniLM has hidden_size={c.hidden_size}, "
                             f"num_heads={c.num_attention_heads}, {c.num_hidden_layers} layers; backbone.vlm asks for "
                             f"{cfg.hidden_size}, {cfg.num_heads}, {cfg.num_layers}")
        self.position_embeddings = bert.embeddings.position_embeddings
        self.token_type = nn.Parameter(bert.embeddings.token_type_embeddings.weight[0].detach().clone())
        self.norm = bert.embeddings.LayerNorm
        self.layers = nn.ModuleList(list(bert.encoder.layer)[: cfg.num_layers])

    def forward(self, inputs_embeds: torch.Tensor, attention_mask: torch.Tensor,
                position_ids: torch.Tensor):
        from transformers.modeling_outputs import BaseModelOutput

        h = self.norm(inputs_embeds + self.position_embeddings(position_ids) + self.token_type)
        for layer in self.layers:
            out = layer(h, attention_mask=attention_mask)
            h = out[0] if isinstance(out, tuple) else out
        return BaseModelOutput(last_hidden_state=h)


def build_language_model(cfg: VLMConfig) -> nn.Module:
    """A randomly initialised transformers ``LlamaModel`` or ``Qwen2Model`` (decoder stack only;
    its token embedding table is unused because the context arrives as ``inputs_embeds``), or
    the pretrained MiniLM layers (``lm: minilm``, ``MiniLMLanguageModel``)."""
    if cfg.lm == "minilm":
        return MiniLMLanguageModel(cfg)
    common = dict(
        vocab_size=1,  # unused embedding table, kept minimal
        hidden_size=cfg.hidden_size,
        num_hidden_layers=cfg.num_layers,
        num_attention_heads=cfg.num_heads,
        num_key_value_heads=cfg.num_heads,  # no grouped-query attention
        intermediate_size=cfg.ffn_size,
        max_position_embeddings=cfg.max_positions,
        rope_theta=10000.0,  # the standard RoPE base (transformers' default)
        initializer_range=cfg.init_std,
        attention_dropout=0.0,
        bos_token_id=None,
        eos_token_id=None,
        pad_token_id=None,
        tie_word_embeddings=False,
        use_cache=False,
    )
    if cfg.lm == "llama":
        from transformers import LlamaConfig, LlamaModel

        lm_cfg, cls = LlamaConfig(**common), LlamaModel
    else:
        from transformers import Qwen2Config, Qwen2Model

        lm_cfg, cls = Qwen2Config(**common), Qwen2Model
    lm_cfg._attn_implementation = cfg.attn_implementation
    model = cls(lm_cfg)
    model.get_input_embeddings().requires_grad_(False)  # never used: no optimizer state, no DDP bucket
    return model


class SmallVLM(nn.Module):
    """Builds the context as input embeddings and runs the language model over it."""

    def __init__(self, cfg: VLMConfig, feature_dim: int, grid_hw: tuple[int, int], num_queries: int) -> None:
        super().__init__()
        self.cfg = cfg
        self.feature_dim = feature_dim
        self.grid_hw = tuple(grid_hw)
        self.num_patches = grid_hw[0] * grid_hw[1]
        self.num_queries = num_queries
        side = math.isqrt(cfg.history_tokens)
        if side > min(grid_hw):
            raise ValueError(f"backbone.vlm.history_tokens={cfg.history_tokens} pools to {side}x{side}, "
                             f"larger than the patch grid {grid_hw}")
        self.history_pool = (side, side)
        h = cfg.hidden_size
        if cfg.text_embedding == "minilm_frozen":
            table = _minilm_word_embeddings()
            if table.shape[0] != cfg.vocab_size:
                raise ValueError(f"backbone.vlm.vocab_size={cfg.vocab_size} but the MiniLM table has {table.shape[0]} rows")
            # Not persistent: the frozen table comes from the installed MiniLM, not the checkpoint.
            self.register_buffer("word_embeddings", table, persistent=False)
            self.text_proj = nn.Linear(table.shape[1], h)
            if cfg.lm == "minilm":  # the words enter the pretrained LM as its own input embeddings
                with torch.no_grad():
                    self.text_proj.weight.copy_(torch.eye(h))
                    self.text_proj.bias.zero_()
        elif cfg.text_embedding == "minilm_contextual":
            self._instruction_encoder = [_instruction_encoder()]  # in a list: kept out of the module tree
            self.text_proj = nn.Linear(self._instruction_encoder[0].dim, h)
        else:
            self.token_embedding = nn.Embedding(cfg.vocab_size, h)
            nn.init.normal_(self.token_embedding.weight, std=0.02)
        if cfg.projector == "linear":
            self.projector = nn.Linear(feature_dim, h)
        else:
            self.projector = nn.Sequential(nn.Linear(feature_dim, h), nn.GELU(), nn.Linear(h, h))
        self.type_embedding = nn.Embedding(len(TOKEN_TYPES), h)
        nn.init.normal_(self.type_embedding.weight, std=0.02)
        self.queries = nn.Parameter(torch.randn(num_queries, h) * 0.02)
        self.lm = build_language_model(cfg)

    @property
    def hidden_size(self) -> int:
        return self.cfg.hidden_size

    def context_length(self, instruction_tokens: int, history_frames: int) -> int:
        return instruction_tokens + history_frames * self.cfg.history_tokens + self.num_patches + self.num_queries

    def embed_instruction(self, ids: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        if self.cfg.text_embedding == "minilm_frozen":
            return self.text_proj(self.word_embeddings[ids])
        if self.cfg.text_embedding == "minilm_contextual":
            mask = torch.ones_like(ids, dtype=torch.bool) if mask is None else mask.bool()
            return self.text_proj(self._instruction_encoder[0](ids, mask))
        return self.token_embedding(ids)

    def check_batch(self, batch: NavBatch) -> None:
        """Shapes must agree with the config: name the field and what was expected."""
        b = batch.batch_size
        li = batch.instruction_ids.shape[1]
        expect = {
            "instruction_ids": (b, li), "instruction_mask": (b, li),
            "current_features": (b, self.num_patches, self.feature_dim),
        }
        if self.cfg.history_frames:
            expect["history_features"] = (b, self.cfg.history_frames, self.num_patches, self.feature_dim)
            expect["history_mask"] = (b, self.cfg.history_frames)
        for name, shape in expect.items():
            got = tuple(getattr(batch, name).shape)
            if got != shape:
                raise ValueError(f"batch.{name} has shape {got}, expected {shape} (backbone.vlm: history_frames="
                                 f"{self.cfg.history_frames}; vision tower: {self.num_patches} patches of width {self.feature_dim})")
        if li > self.cfg.max_instruction_tokens:
            raise ValueError(f"batch.instruction_ids has {li} tokens, more than backbone.vlm.max_instruction_tokens="
                             f"{self.cfg.max_instruction_tokens}")
        if int(batch.instruction_ids.max()) >= self.cfg.vocab_size or int(batch.instruction_ids.min()) < 0:
            raise ValueError(f"batch.instruction_ids outside [0, {self.cfg.vocab_size}) (backbone.vlm.vocab_size)")

    def encode_context(self, batch: NavBatch) -> Context:
        self.check_batch(batch)
        b = batch.batch_size
        device = self.queries.device
        types = self.type_embedding.weight
        text = self.embed_instruction(batch.instruction_ids, batch.instruction_mask) + types[TOKEN_TYPES["instruction"]]
        parts: list[torch.Tensor] = []
        valid: list[torch.Tensor] = []
        if self.cfg.context_order == "instruction_first":
            parts.append(text)
            valid.append(batch.instruction_mask.bool())
        if self.cfg.history_frames:
            th = self.cfg.history_frames
            gh, gw = self.grid_hw
            hist = batch.history_features.reshape(b * th, gh, gw, self.feature_dim).permute(0, 3, 1, 2)
            pooled = nn.functional.adaptive_avg_pool2d(hist, self.history_pool).flatten(2).transpose(1, 2)
            hist_tokens = self.projector(pooled).reshape(b, th * self.cfg.history_tokens, -1)
            parts.append(hist_tokens + types[TOKEN_TYPES["history"]])
            valid.append(batch.history_mask.bool().repeat_interleave(self.cfg.history_tokens, dim=1))
        visual_tokens = self.projector(batch.current_features)  # V_t (B, Np, H)
        parts.append(visual_tokens + types[TOKEN_TYPES["current"]])
        valid.append(torch.ones(b, self.num_patches, dtype=torch.bool, device=device))
        if self.cfg.context_order == "frames_first":  # NaVILA's / LLaVA's order: the text after the images
            parts.append(text)
            valid.append(batch.instruction_mask.bool())
        parts.append((self.queries + types[TOKEN_TYPES["query"]]).unsqueeze(0).expand(b, -1, -1))
        valid.append(torch.ones(b, self.num_queries, dtype=torch.bool, device=device))
        inputs_embeds = torch.cat(parts, dim=1)
        valid_mask = torch.cat(valid, dim=1)
        lc = inputs_embeds.shape[1]
        return Context(
            inputs_embeds=inputs_embeds,
            mask4d=causal_context_mask(valid_mask),
            position_ids=real_positions(valid_mask),
            valid=valid_mask,
            visual_tokens=visual_tokens,
            patch_features=batch.current_features,
            query_index=torch.arange(lc - self.num_queries, lc, device=device),
        )

    def run_lm(self, inputs_embeds: torch.Tensor, mask4d: torch.Tensor,
               position_ids: torch.Tensor | None = None) -> torch.Tensor:
        if position_ids is None:
            position_ids = torch.arange(inputs_embeds.shape[1], device=inputs_embeds.device)[None]
        if int(position_ids.max()) >= self.cfg.max_positions:
            raise ValueError(f"sequence needs position {int(position_ids.max())}, beyond backbone.vlm.max_positions="
                             f"{self.cfg.max_positions}")
        device_type = inputs_embeds.device.type
        if device_type == "cuda" and torch.is_autocast_enabled(device_type):
            # fused SDPA kernels want the additive mask in the query dtype (bf16 under autocast)
            dtype = torch.get_autocast_dtype(device_type)
            mask4d = mask4d.clamp(min=torch.finfo(dtype).min).to(dtype)
        out = self.lm(inputs_embeds=inputs_embeds, attention_mask=mask4d, position_ids=position_ids)
        return out.last_hidden_state

    @staticmethod
    def query_states(hidden: torch.Tensor, ctx: Context) -> torch.Tensor:
        return hidden.index_select(1, ctx.query_index)  # (B, Q, H)


class FineReadout(nn.Module):
    """How the head sees the processed FINE tokens, Eq. (fine_action): the head's input
    h_t (B, Q, H) becomes h_t + W_o MHA(LN(h_t), LN(F~), LN(F~)) over F~ = [E~exp; e~imp].

    W_o starts at zero, so attaching FINE leaves the head's initial function unchanged and
    the head's interface (it still receives a (B, Q, H) tensor) does not change at all."""

    def __init__(self, hidden: int, heads: int) -> None:
        super().__init__()
        self.norm_q = nn.LayerNorm(hidden)
        self.norm_kv = nn.LayerNorm(hidden)
        self.attn = nn.MultiheadAttention(hidden, heads, batch_first=True)
        nn.init.zeros_(self.attn.out_proj.weight)
        nn.init.zeros_(self.attn.out_proj.bias)

    def forward(self, h_t: torch.Tensor, fine_tokens: torch.Tensor) -> torch.Tensor:
        kv = self.norm_kv(fine_tokens)
        read, _ = self.attn(self.norm_q(h_t), kv, kv, need_weights=False)
        return h_t + read


class SmallVLMBackbone(nn.Module):
    """The Backbone calls both embedded policies share: they delegate context building, the
    language model and the query read-out to ``self.vlm`` and attach one ``FineReadout``.
    Subclasses set ``self.cfg`` (a BackboneConfig), ``self.vlm`` and ``self.fine_readout``."""

    cfg: "BackboneConfig"
    vlm: SmallVLM
    fine_readout: "FineReadout | None"
    # each row of act() is what that sample computes alone (padding honoured through the masks
    # and real_positions): the server may batch sessions' steps into one forward
    batchable_act = True

    @property
    def hidden_size(self) -> int:
        return self.vlm.hidden_size

    def encode_context(self, batch: NavBatch) -> Context:
        return self.vlm.encode_context(batch)

    def run_lm(self, inputs_embeds, mask4d, position_ids=None):
        return self.vlm.run_lm(inputs_embeds, mask4d, position_ids)

    def query_states(self, hidden: torch.Tensor, ctx: Context) -> torch.Tensor:
        return self.vlm.query_states(hidden, ctx)

    @classmethod
    def processor(cls, cfg: "BackboneConfig", **kwargs):
        """Both embedded policies read MiniLM ids and f_enc features (``SmallVLMProcessor``)."""
        from finevln.backbones.small_vlm.processor import SmallVLMProcessor

        return SmallVLMProcessor(cfg.vlm.max_instruction_tokens, **kwargs)

    def extend_positions(self, position_ids: torch.Tensor, extra: int) -> torch.Tensor:
        return extend_positions(position_ids, extra)  # 1-D rotary positions (Llama / Qwen2)

    def parameter_groups(self) -> dict[str, list[nn.Parameter]]:
        """"lm": the small VLM (the part grounding pretraining trains: text projection, frame
        projector, type embeddings, head queries, language model); "head": the action head and
        everything else the backbone owns (new at fine-tuning; at ``train.lr_lm`` too).
        The frozen vision tower is not part of the policy (its features are precomputed once
        per frame), so there is no "vision" group."""
        vlm = {id(p) for p in self.vlm.parameters()}
        return {"lm": [p for p in self.vlm.parameters() if p.requires_grad],
                "head": [p for p in self.parameters() if p.requires_grad and id(p) not in vlm]}

    def attach_fine(self, num_tokens: int) -> None:
        if num_tokens > 0 and self.fine_readout is None:
            device = next(self.vlm.parameters()).device
            self.fine_readout = FineReadout(self.hidden_size, self.cfg.fine_readout_heads).to(device)


def condition_on_fine(readout: FineReadout | None, h_t: torch.Tensor, fine_tokens: torch.Tensor | None) -> torch.Tensor:
    if fine_tokens is None:
        return h_t
    if readout is None:
        raise RuntimeError("FINE tokens were given but the backbone has no FINE readout; call attach_fine first")
    return readout(h_t, fine_tokens)
